"""MonoScene (monocular 3D semantic scene completion) in Rust: inference from numpy images,
safe checkpoint loading, ONNX export, the interactive view and the SSC metrics.

Errors are exceptions with one-line messages: ``OSError`` (``FileNotFoundError``,
``PermissionError``) when a file cannot be read or written, ``ValueError`` for anything wrong
with what was given (a malformed file, an array of the wrong dtype or shape), ``RuntimeError``
for a failure of the computation itself.
"""

import os
from typing import Any, Dict, List, Literal, Optional, Tuple, Union, final, overload

import numpy as np
import numpy.typing as npt

__all__ = [
    "__version__",
    "Camera",
    "Predictor",
    "export_onnx",
    "load_checkpoint",
    "ssc_metrics",
    "write_html",
]

__version__: str

_PathLike = Union[str, os.PathLike[str]]
_Image = Union[_PathLike, npt.NDArray[np.uint8]]

@final
class Camera:
    """Where an image's camera comes from."""

    @staticmethod
    def nyu_scan(path: _PathLike) -> "Camera":
        """The camera of a NYUv2 ``.bin`` scan (pose and volume origin); the image must be
        the dataset's 640x480. A missing file raises ``FileNotFoundError``."""
    @staticmethod
    def kitti(calib: _PathLike) -> "Camera":
        """The camera of a SemanticKITTI sequence's ``calib.txt`` (``P2`` and ``Tr``)."""
    @staticmethod
    def kitti360() -> "Camera":
        """KITTI-360's rectified perspective camera 00."""
    @staticmethod
    def pinhole(
        intrinsics: npt.ArrayLike, pose: Optional[npt.ArrayLike] = None
    ) -> "Camera":
        """Any pinhole camera: ``intrinsics`` a 3x3 matrix K in pixels of the image as
        given (``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``: a skew or another last row is
        refused), ``pose`` an optional 4x4 camera-to-scene matrix (scene z up, the camera
        looking along its z, image y down; ``None`` places the dataset's volume in front of
        the camera)."""

@final
class Predictor:
    """A loaded MonoScene network: labels from an image and its camera."""

    @staticmethod
    def load(
        path: _PathLike, threads: Optional[int] = None, device: str = "cpu"
    ) -> "Predictor":
        """Loads an official Lightning ``.ckpt`` (no pickle is executed) or a
        ``.safetensors`` of ours onto ``device`` (``"cpu"``, ``"cuda"`` or ``"cuda:N"``; CUDA
        needs a build with the ``cuda`` feature, else RuntimeError; an unknown name is
        ValueError); ``threads`` sets the size of its own CPU thread pool, 1 to 1024
        (default: one thread per core, shared). A process forked after monoscene started its
        threads raises RuntimeError: give multiprocessing the ``"spawn"`` start method."""
    @property
    def dataset(self) -> Literal["NYU", "kitti", "kitti_360"]:
        """The dataset geometry the network was trained for."""
    @property
    def grid_shape(self) -> Tuple[int, int, int]:
        """The output grid's shape ``(X, Y, Z)``: 60x36x60 (NYUv2), 256x256x32 (KITTI)."""
    @property
    def class_names(self) -> List[str]:
        """The class names, index = class id (0 = empty)."""
    @overload
    def predict(
        self, image: _Image, camera: Camera, logits: Literal[False] = False
    ) -> npt.NDArray[np.uint8]: ...
    @overload
    def predict(
        self, image: _Image, camera: Camera, logits: Literal[True]
    ) -> Tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32]]: ...
    @overload
    def predict(self, image: _Image, camera: Camera, logits: bool = False) -> Any:
        """Predicts one image: ``image`` a path or a C-contiguous uint8 array, ``(H, W, 3)``
        RGB, ``(H, W, 4)`` RGBA or ``(H, W)`` grey; ``camera`` a :class:`Camera`. Returns the
        labels, a uint8 array of ``grid_shape``; with ``logits=True`` the pair ``(labels,
        logits)``, the logits a float32 array ``(C, X, Y, Z)``. The GIL is released while the
        network runs."""

def load_checkpoint(
    path: _PathLike,
) -> Tuple[Dict[str, npt.NDArray[Any]], Dict[str, Any]]:
    """Reads a MonoScene checkpoint (official ``.ckpt`` or our ``.safetensors``), or any torch
    state dict (a ``.pth``, zip or of torch < 1.6), without executing any of its pickle: a safe
    replacement for ``torch.load`` of such a file.

    Returns ``(weights, hyper_parameters)``: the state dict as numpy arrays in the stored
    dtype (bfloat16 as float32, bool as uint8; int8 is refused), sorted by key, and the
    ``.ckpt``'s ``hyper_parameters`` (tensors as arrays) or what a safetensors file of ours
    stores. A pickle that asks to
    call anything beyond plain data is read as inert data, with a ``UserWarning``."""

def export_onnx(
    checkpoint: _PathLike,
    output: _PathLike,
    opset: int = 17,
    fp16: bool = False,
    image_size: Optional[Tuple[int, int]] = None,
    with_relations: bool = False,
) -> Dict[str, Any]:
    """Exports a checkpoint to the ONNX file ``output`` (and its ``.json`` sidecar), every
    key and shape checked first, every file written atomically; ``image_size`` is
    ``(H, W)``. Returns what was written (``model_path``, ``model_bytes``,
    ``external_data``, ``sidecar_path``, ``opset``, ``ir_version``, ``fp16``,
    ``parameter_count``)."""

def write_html(
    path: _PathLike,
    labels: npt.NDArray[np.uint8],
    image: _Image,
    camera: Camera,
    dataset: str = "NYU",
    truth: Optional[npt.NDArray[np.uint8]] = None,
    title: Optional[str] = None,
) -> None:
    """Writes the interactive 3D view (one self-contained HTML file) of ``labels``, a uint8
    grid of the dataset's output shape predicted from ``image`` seen by ``camera``;
    ``truth`` is shown beside it. Written atomically."""

def ssc_metrics(
    pred: npt.NDArray[Any],
    target: npt.NDArray[Any],
    dataset: Optional[str] = None,
    n_classes: Optional[int] = None,
    fov_mask: Optional[npt.NDArray[Any]] = None,
) -> Dict[str, Any]:
    """The semantic scene completion scores of ``pred`` against ``target``, as the
    reference's ``SSCMetrics``: ``pred`` class ids of the target's shape ``(B, X, Y, Z)``
    (or float32 scores ``(B, C, X, Y, Z)``, argmax'ed), ``target`` class ids with 255
    unknown. Give ``dataset`` (``"NYU"``, ``"kitti"``, ``"kitti_360"``) or ``n_classes``
    (at most 255). Returns
    ``precision``, ``recall``, ``iou`` (scene completion), ``miou``, ``iou_per_class``,
    ``class_names``; with ``fov_mask``, also ``in_fov`` and ``out_fov`` dicts of the same
    scores."""
