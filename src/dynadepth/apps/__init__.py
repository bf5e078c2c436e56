"""Editing effects on a finished workspace (paper Sec. 5.4): object insertion, light insertion and 3D
proxy segmentation. Each reads the workspace's frames, depth and cameras (:func:`dynadepth.export.load_results`)
and writes into WS/out/."""
