"""A static top-down picture of a run: true vs estimated trajectory, markers, boxes.

Drawn with Pillow (already installed with rerun-sdk), so it needs no plotting library.
"""

from __future__ import annotations

from pathlib import Path

from PIL import Image, ImageDraw, ImageFont

from services.nodes.recorder.scene import ESTIMATED_COLOR, MARKER_COLOR, TRUE_COLOR
from shared.contract.messages import Marker, SimInfo

SIZE = (1000, 1000)  # px
MARGIN = 60  # px


def draw_trajectories(
    path: Path,
    true_path: list[tuple[float, float]],
    estimated_path: list[tuple[float, float]],
    markers: list[Marker],
    info: SimInfo | None,
) -> None:
    points = true_path + estimated_path
    if info is not None:
        points += list(info.course)
        for box in info.boxes:
            points += [(box.center[0] - box.size[0] / 2, box.center[1] - box.size[1] / 2),
                       (box.center[0] + box.size[0] / 2, box.center[1] + box.size[1] / 2)]
    if not points:
        points = [(0.0, 0.0)]
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    span = max(max(xs) - min(xs), max(ys) - min(ys), 0.5) * 1.1
    cx, cy = (min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2
    scale = (SIZE[0] - 2 * MARGIN) / span

    def px(x: float, y: float) -> tuple[float, float]:  # world (y up) -> image (y down)
        return SIZE[0] / 2 + (x - cx) * scale, SIZE[1] / 2 - (y - cy) * scale

    image = Image.new("RGB", SIZE, (250, 250, 247))
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default()
    if info is not None:
        for box in info.boxes:
            x0, y0 = px(box.center[0] - box.size[0] / 2, box.center[1] + box.size[1] / 2)
            x1, y1 = px(box.center[0] + box.size[0] / 2, box.center[1] - box.size[1] / 2)
            draw.rectangle((x0, y0, x1, y1), fill=(215, 165, 100), outline=(150, 100, 40))
        course = [px(x, y) for x, y in info.course]
        draw.line(course + course[:1], fill=(190, 190, 190), width=1)
    # The truth drawn wider underneath, so both show where they overlap.
    for trajectory, color, width in ((true_path, TRUE_COLOR, 5), (estimated_path, ESTIMATED_COLOR, 2)):
        if len(trajectory) > 1:
            draw.line([px(x, y) for x, y in trajectory], fill=color, width=width)
    for marker in markers:
        if marker.odom is not None:
            x, y = px(marker.odom.x, marker.odom.y)
            draw.ellipse((x - 4, y - 4, x + 4, y + 4), fill=MARKER_COLOR)
    draw.text((MARGIN, 20), "true trajectory", fill=TRUE_COLOR, font=font)
    draw.text((MARGIN + 140, 20), "odometry estimate", fill=ESTIMATED_COLOR, font=font)
    draw.text((MARGIN + 300, 20), f"markers ({len(markers)}, at odometry)", fill=MARKER_COLOR, font=font)
    metre = scale
    draw.line((MARGIN, SIZE[1] - 30, MARGIN + metre, SIZE[1] - 30), fill=(60, 60, 60), width=2)
    draw.text((MARGIN, SIZE[1] - 25), "1 m", fill=(60, 60, 60), font=font)
    image.save(path)
