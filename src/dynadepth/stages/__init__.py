"""The pipeline's stages, one module each: frames, flow, prior, masks, cameras, scale, optimize.

Each module defines ``STAGE`` (:class:`dynadepth.stages.base.Stage`): its settings, the stages it reads
and its computation, built from the algorithms in :mod:`dynadepth.prepare` and :mod:`dynadepth.optimize`.
:mod:`dynadepth.pipeline` runs them in order.
"""
