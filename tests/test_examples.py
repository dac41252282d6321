"""Every script in examples/ runs unattended on a short synthetic recording, with sane results."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_example_is_tested_and_has_the_fixed_shape():
    names = sorted(p.stem for p in EXAMPLES.glob("[0-9][0-9]_*.py"))
    assert names == ["00_calibrate", "01_fit_calibration", "02_estimate", "03_stitch_panorama"]
    for name in names:
        text = (EXAMPLES / f"{name}.py").read_text()
        assert text.startswith('"""') and "Shows:" in text and "def main(" in text, name
        assert 30 <= len(text.splitlines()) <= 80, name


def test_calibrate_example_finds_the_static_start(capsys):
    out = _load("00_calibrate").main(duration_s=8.0)
    assert abs(out["static_samples"] - out["true_static_samples"]) < 15
    assert out["gyro_rms_rad_s"] < 0.05
    assert "static start" in capsys.readouterr().out


def test_fit_calibration_example_recovers_the_board(tmp_path):
    module = _load("01_fit_calibration")
    c = module.main(sets=2, duration_s=10.0, out=str(tmp_path / "c.json"))
    assert c.acc_channels == module.BOARD.acc_channels
    assert c.gyro_channels == module.BOARD.gyro_channels
    assert (tmp_path / "c.json").exists()


def test_estimate_example_scores_both_methods():
    maes = _load("02_estimate").main(duration_s=8.0)
    assert set(maes) == {"integrate", "smoother"}
    assert maes["smoother"]["roll"] < 1.0 and maes["smoother"]["pitch"] < 1.0


def test_stitch_example_writes_a_panorama(tmp_path):
    out = tmp_path / "pano.png"
    report = _load("03_stitch_panorama").main(
        duration_s=6.0, camera_rate_hz=4.0, width=480, truth=True, out=str(out)
    )
    assert report["frames_used"] > 10 and report["coverage"] > 0.05
    assert out.stat().st_size > 1000
