"""
The browser app: two images in; the coloured disparity, the left-right check, depth and an interactive point cloud
out, with the PFM, the 16-bit PNG and the PLY to download. `vitas-hf app` (or `python -m vitas_hf.app`) serves it;
`app/app.py` is the same app as a Hugging Face Space.

- `prediction`: [`predict_pair`], one request without Gradio: [`PairInputs`] and [`AppOptions`] in, an
  [`AppResult`] out.
- `model3d`: the 3D view's file, a bounded share of the points as a glTF binary of points.
- `examples`: the shipped Motorcycle pair, the one-click example.
- `interface`: the Gradio page and its server ([`~vitas_hf.app.interface.launch`]); the only module that imports
  Gradio, so it is not imported here.
"""

from .examples import EXAMPLE_FILES, example_folder
from .model3d import MAX_VIEW_POINTS, view_points, write_points_glb
from .prediction import APP_MAX_SIZE, AppOptions, AppResult, PairInputs, predict_pair

__all__ = [
    "APP_MAX_SIZE",
    "EXAMPLE_FILES",
    "MAX_VIEW_POINTS",
    "AppOptions",
    "AppResult",
    "PairInputs",
    "example_folder",
    "predict_pair",
    "view_points",
    "write_points_glb",
]
