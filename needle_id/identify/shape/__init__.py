"""What real needle shapes say about the model: the AMIRo stepped insertions (stereo camera).

Data: public repository dlezcan1/AMIRo (Johns Hopkins), experiment
``needle_3CH_3AA/02-09-2021_Insertion-Expmt-2`` (no licence stated: only read,
never copied).  A 0.9 mm bevel-tip needle stopped at 75, 80, 85 and 90 mm; camera
centrelines of insertion 1 and the lab's FBG fits of 9 insertions.

Modules, one job each: :mod:`.camera` (reader, plane and chord frame),
:mod:`.model` (settled model shape after a stepped insertion), :mod:`.compare`
(joint fit, residuals, profile), :mod:`.analysis` (the whole check),
:mod:`.report` (files, atomically).
"""

from __future__ import annotations

from .analysis import ShapeCheck, ShapeCheckSettings, analyse_shapes
from .camera import CameraShape, FbgFit, read_camera_shape, read_fbg_fit
from .compare import ShapeFit, ShapeFitter, chord_deviation
from .model import ShapeModel, ShapeParams, stepped_shapes
from .report import write_shape_report

__all__ = ["ShapeCheck", "ShapeCheckSettings", "analyse_shapes", "CameraShape", "FbgFit", "read_camera_shape",
           "read_fbg_fit", "ShapeFit", "ShapeFitter", "chord_deviation", "ShapeModel", "ShapeParams",
           "stepped_shapes", "write_shape_report"]
