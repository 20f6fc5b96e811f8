"""``MakeRenderEngineVtk`` with Mesa's software rasterizer on the calling thread.

Without a GPU, headless EGL renders with Mesa's llvmpipe, which by default splits every frame
among one rasterizer thread per core and makes the caller wait for them. At this project's
image sizes the hand-off costs about as much as the parallel raster saves, and the threads
compete with torch and the job's worker processes for the same cores. On the calling thread
(``LP_NUM_THREADS=0``), with the same pixels, a cart-pole frame (128 x 64) renders and stacks in
0.95-1.27 ms against 1.32-1.61 ms with the threads (medians of three processes each, 2-core
machine); the rally car's 160 x 80 frame shows no difference beyond the machine's spread
(3.8-4.6 ms against 3.3-5.4 ms).

Mesa reads ``LP_NUM_THREADS`` when the process creates its first rendering context, so the
setting holds for the whole process; a value the user set beforehand is kept. A GPU driver
ignores it.
"""

import os

from pydrake.geometry import MakeRenderEngineVtk, RenderEngineVtkParams

RASTERIZER_THREADS_VARIABLE = "LP_NUM_THREADS"
"""Mesa llvmpipe's rasterizer thread count (0: on the calling thread)."""


def MakeCallerThreadRenderEngineVtk(params: RenderEngineVtkParams):  # noqa: N802 (Drake naming)
    """``MakeRenderEngineVtk(params)``, with llvmpipe rasterizing on the calling thread unless
    ``LP_NUM_THREADS`` is already set in the environment."""
    os.environ.setdefault(RASTERIZER_THREADS_VARIABLE, "0")
    return MakeRenderEngineVtk(params)
