"""The demo's recording as a user sees it, in the real Rerun viewer on software Vulkan
(Debian's `mesa-vulkan-drivers`; `.ci/run` installs it and `xvfb`): streamed live to a
headless viewer (`demo --viewer URL`), and the file opened afterwards in a viewer window on
Xvfb; each screenshot's pixels checked for the truth and the estimate along the course."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from rerun.experimental import ViewerClient

from services.nodes.recorder.scene import ESTIMATED_COLOR, TRUE_COLOR
from tests.conftest import free_port, run_cli, wait_for

WINDOW = (1600, 1000)  # logical points; the screenshot has the viewer's pixels per point
# A screen larger than the window: the pointer starts at the screen's centre, outside the
# window, where it hovers over nothing.
SCREEN = "3400x2200x24"
COLOR_TOLERANCE = 30  # per channel: the viewer shades lines a little
SIDE_BAND = 0.04  # of the course's size: how close to a side of the course a pixel counts as on it
CORNER_MARGIN = 0.15  # of a side's length at each end: the corners' markers and labels cover the lines


def _vulkan_software_driver() -> bool:
    return any(Path(d).glob("lvp_icd*.json") for d in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d"))


def screenshot(rrd: Path, png: Path, timeout: float = 240) -> None:
    """Render `rrd` in the viewer and save what its window shows to `png`."""
    read, write = os.pipe()
    xvfb = subprocess.Popen(["Xvfb", "-displayfd", str(write), "-screen", "0", SCREEN, "-nolisten", "tcp"],
                            pass_fds=(write,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write)
    try:
        with os.fdopen(read) as displayfd:
            display = displayfd.readline().strip()
        assert display, "Xvfb did not start"
        env = {**os.environ, "DISPLAY": f":{display}"}
        viewer = subprocess.run(
            [sys.executable, "-m", "rerun", "--renderer", "vulkan", "--window-size", "x".join(map(str, WINDOW)),
             "--screenshot-to", str(png), str(rrd)],
            env=env, capture_output=True, text=True, timeout=timeout)
        assert viewer.returncode == 0 and png.exists(), viewer.stderr[-3000:]
    finally:
        xvfb.terminate()
        xvfb.wait(timeout=10)


def _mask(pixels: np.ndarray, color: tuple[int, int, int]) -> np.ndarray:
    return (np.abs(pixels[..., :3].astype(int) - np.array(color)) <= COLOR_TOLERANCE).all(axis=-1)


def sides_covered(mask: np.ndarray, course: tuple[int, int, int, int], parts: int = 4) -> list[int]:
    """For each side of the course's pixel rectangle (left, top, right, bottom), in how
    many of `parts` equal stretches along it `mask` has a pixel near the side. The
    stretches leave out the corners, where the markers and their labels are drawn."""
    x0, y0, x1, y1 = course
    band = max(3, int(SIDE_BAND * max(x1 - x0, y1 - y0)))
    ys, xs = np.nonzero(mask)
    covered = []
    for vertical, at in ((True, x0), (False, y0), (True, x1), (False, y1)):
        near = np.abs((xs if vertical else ys) - at) <= band
        along = (ys if vertical else xs)[near]
        lo, hi = (y0, y1) if vertical else (x0, x1)
        margin = CORNER_MARGIN * (hi - lo)
        lo, hi = lo + margin, hi - margin
        inside = along[(along >= lo) & (along < hi)]
        covered.append(len(set((((inside - lo) * parts) // max(1, hi - lo)).astype(int).tolist())))
    return covered


def headless_viewer(port: int) -> subprocess.Popen:
    """A viewer without a window, listening on `port` (what `demo --viewer URL` streams to)."""
    # A session of its own: `python -m rerun` starts the viewer binary as a child, and both go.
    return subprocess.Popen([sys.executable, "-m", "rerun", "--headless", "--port", str(port), "--window-size",
                             "x".join(map(str, WINDOW))], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def _connect(url: str) -> ViewerClient | None:
    try:
        client = ViewerClient.connect(url)
        client.get_location()  # answers once the viewer runs
        return client
    except Exception:  # noqa: BLE001  (not listening yet: any of the bindings' errors)
        return None


def check_course_view(png: Path) -> None:
    """The top-down view shows one lap: the truth's green rectangle in the course's
    proportions, with the estimate's orange along every side."""
    pixels = np.asarray(Image.open(png).convert("RGB"))
    height, width, _ = pixels.shape
    # The top-down view: the left three fifths, below the title bar, above the description.
    view = pixels[int(0.05 * height):int(0.78 * height), :int(0.6 * width)]
    truth, estimate = _mask(view, TRUE_COLOR), _mask(view, ESTIMATED_COLOR)
    ys, xs = np.nonzero(truth)
    assert len(xs) > 200, f"{png.name}: {len(xs)} pixels of the truth's green"
    course = (int(np.percentile(xs, 1)), int(np.percentile(ys, 1)), int(np.percentile(xs, 99)),
              int(np.percentile(ys, 99)))
    assert course[2] - course[0] > 0.3 * view.shape[1] and course[3] - course[1] > 0.4 * view.shape[0], course
    assert (course[3] - course[1]) / (course[2] - course[0]) == pytest.approx(3.75 / 2.9, rel=0.15)
    # Both colours along every side: the estimate is visible beside the truth, not under it.
    assert sides_covered(truth, course) == [4, 4, 4, 4], png.name
    assert min(sides_covered(estimate, course)) >= 3, (png.name, sides_covered(estimate, course))


@pytest.mark.skipif(shutil.which("Xvfb") is None or not _vulkan_software_driver(),
                    reason="needs xvfb and mesa-vulkan-drivers (`.ci/run` installs them)")
def test_the_viewer_shows_truth_and_estimate_along_the_whole_course_live_and_from_the_file(tmp_path):
    port = free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    viewer = headless_viewer(port)
    try:
        client = wait_for(lambda: _connect(url), timeout=60, what="the headless viewer")
        run_dir = tmp_path / "run"
        demo = run_cli("demo", "--laps", "1", "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir",
                       str(run_dir), "--viewer", url)
        assert demo.returncode == 0, demo.stderr[-3000:]
        live = tmp_path / "live.png"
        client.save_screenshot(str(live))
        check_course_view(live)
    finally:
        os.killpg(viewer.pid, signal.SIGTERM)
        viewer.wait(timeout=20)
    from_file = tmp_path / "viewer.png"
    screenshot(run_dir / "mission.rrd", from_file)
    check_course_view(from_file)
