"""`wheelmesh bench --only messaging`'s paced runs, between real processes: every message
arrives, and the receiver's CPU is read by thread (Zenoh's apart from Python's), with
Zenoh's receiving runtime on as many threads as asked; and the bench without the ros2 extra."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from services.tools.bench.messaging import paced_cost
from services.tools.supervision import REPO

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("rx_workers", [1, 2])
def test_a_paced_run_counts_every_message_and_the_receivers_cpu_by_thread(rx_workers):
    cost = paced_cost(rx_workers, count=1000, period_s=0.001)
    assert (cost.rx_workers, cost.messages, cost.period_ms) == (rx_workers, 1000, 1.0)
    # (per thread, /proc counts CPU in 10 ms ticks: a thread's share of a short run can read 0)
    assert cost.cpu_us_per_message > 0 and min(cost.zenoh_threads_us, cost.python_threads_us) >= 0
    assert cost.cpu_us_per_message == pytest.approx(cost.zenoh_threads_us + cost.python_threads_us)


def test_the_bench_without_the_ros2_extra_skips_its_ros2_section_in_one_line(tmp_path):
    """`wheelmesh bench` where rclpy cannot be imported (a package of that name that
    fails, first on the path) runs on, and says how to include the section."""
    shadow = tmp_path / "shadow" / "rclpy"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text('raise ModuleNotFoundError("No module named \'rclpy\'", name="rclpy")\n')
    output = tmp_path / "bench.json"
    done = subprocess.run([sys.executable, "-m", "services.cli", "bench", "--only", "ros2", "--output", str(output)],
                          cwd=REPO, env={**os.environ, "PYTHONPATH": str(shadow.parent)}, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "skipped: the ros2 extra is not installed (ModuleNotFoundError: No module named 'rclpy'); to include it: " \
           "uv sync --inexact --extra ros2 --extra ros2-build" in done.stdout, done.stdout
    assert json.loads(output.read_text())["ros2_skipped"].startswith("the ros2 extra is not installed")
