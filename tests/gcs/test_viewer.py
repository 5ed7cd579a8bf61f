"""``swarmtrack view``: the real rerun viewer (the one rerun-sdk installs), headless, on a real
recording, driven through rerun's viewer-control API, with its screenshot read back."""

from __future__ import annotations

import glob
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs.recording import MissionRecording, vehicle_color
from gcs.recording_reader import read_recording
from tests.gcs.test_recording import EPOCH_S, Feed, fly, make_mission

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(
    not glob.glob("/usr/share/vulkan/icd.d/*.json"),
    reason="no Vulkan driver for the headless viewer: apt-get install mesa-vulkan-drivers libvulkan1 (CPU rendering)")


def view(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs", "view", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout_s)


@pytest.fixture
def recorded(tmp_path) -> Path:
    """Three vehicles and a target for t = -0.3 .. 2.6 s; vehicle 3 appears only from t = 0.3 s."""
    mission = make_mission()
    run = tmp_path / "run"
    run.mkdir()
    recording = MissionRecording(mission, run / "mission.rrd", epoch_unix_s=EPOCH_S)
    fly(recording, Feed(mission))
    recording.close()
    return run


def pixels_near(image: np.ndarray, color: tuple[int, int, int], tolerance: int = 40) -> int:
    rgb = image[..., :3].astype(int)
    return int((np.abs(rgb - np.array(color)).max(axis=-1) <= tolerance).sum())


def test_the_viewer_opens_a_finished_recording_following_its_end_and_saves_the_picture(recorded, tmp_path):
    import matplotlib.image

    shot = tmp_path / "viewer.png"
    result = view(str(recorded), "--headless", "--screenshot", str(shot), "--window-size", "1200x800")
    assert result.returncode == 0, result.stderr
    match = re.search(r"following mission time, at (-?[\d.]+) s of (-?[\d.]+) \.\. (-?[\d.]+) s", result.stdout)
    assert match, result.stdout
    cursor_s, start_s, end_s = map(float, match.groups())
    data = read_recording(recorded / "mission.rrd")
    last_s = max(entity.times_s.max() for entity in data.values() if len(entity.times_s))
    first_s = min(entity.times_s.min() for entity in data.values() if len(entity.times_s))
    # the viewer's own report: its cursor at the recording's last instant (following), not its first
    assert end_s == pytest.approx(last_s, abs=1e-3) and start_s == pytest.approx(first_s, abs=1e-3)
    assert cursor_s == pytest.approx(end_s, abs=1e-3)
    image = matplotlib.image.imread(str(shot))
    image = (image * 255).astype(np.uint8) if image.dtype != np.uint8 else image
    assert image.shape[0] >= 800 and image.shape[1] >= 1200  # window size in points (scale factor >= 1)
    map_area = image[: image.shape[0] * 3 // 5, : image.shape[1] * 3 // 5]
    # vehicle 3 exists only from t = 0.3 s: drawn at the end, absent at the start of the recording
    assert pixels_near(map_area, vehicle_color(3)) > 20
    assert pixels_near(map_area, vehicle_color(1)) > 20


def test_bad_arguments_are_one_line_and_status_2(tmp_path):
    missing = view(str(tmp_path / "nothing-here"))
    assert missing.returncode == 2
    assert missing.stderr.strip().count("\n") == 0 and "no such recording" in missing.stderr
    headless_without_picture = view(str(tmp_path), "--headless")
    assert headless_without_picture.returncode == 2 and "--screenshot" in headless_without_picture.stderr
    bad_size = view(str(tmp_path), "--window-size", "big")
    assert bad_size.returncode == 2 and "WxH" in bad_size.stderr


def test_a_file_that_is_not_a_recording_is_an_error_not_a_hang(tmp_path):
    fake = tmp_path / "mission.rrd"
    fake.write_bytes(b"not an rrd file at all\n" * 10)
    result = view(str(fake), "--headless", "--screenshot", str(tmp_path / "x.png"), "--load-timeout-s", "10")
    assert result.returncode == 1
    assert result.stderr.startswith("swarmtrack view: error:") and result.stderr.strip().count("\n") == 0
