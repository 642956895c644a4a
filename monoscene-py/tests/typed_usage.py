"""A user's typed program: `test_stub_matches_the_module` runs `mypy --strict` on it, never
Python (it names files that need not exist)."""

from pathlib import Path

import numpy as np
import numpy.typing as npt

import monoscene


def run(checkpoint: Path, image: npt.NDArray[np.uint8], want_logits: bool) -> float:
    predictor = monoscene.Predictor.load(checkpoint, threads=2, device="cpu")
    camera = monoscene.Camera.pinhole([[518.9, 0.0, 320.0], [0.0, 519.5, 240.0], [0.0, 0.0, 1.0]])
    labels: npt.NDArray[np.uint8] = predictor.predict(image, camera)
    pair = predictor.predict("room_color.jpg", monoscene.Camera.nyu_scan("room.bin"), logits=True)
    scores: npt.NDArray[np.float32] = pair[1]
    either = predictor.predict(image, camera, logits=want_logits)
    weights, hparams = monoscene.load_checkpoint(checkpoint)
    report = monoscene.export_onnx(checkpoint, Path("model.onnx"), opset=17, fp16=False)
    monoscene.write_html("view.html", labels, image, camera, dataset=predictor.dataset)
    metrics = monoscene.ssc_metrics(labels[None], labels[None], dataset="NYU")
    size: tuple[int, int, int] = predictor.grid_shape
    names: list[str] = predictor.class_names
    print(either, weights, hparams, report, size, names, scores.shape, monoscene.__version__)
    return float(metrics["miou"])
