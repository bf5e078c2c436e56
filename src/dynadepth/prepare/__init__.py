"""Pre-processing (paper Sec. 3.2): from a video file to frames, flow, prior, masks, cameras and scale.

One module per stage; :mod:`dynadepth.prepare.workspace` keeps their fingerprints. The orchestrator is
:func:`dynadepth.pipeline.run`.
"""
