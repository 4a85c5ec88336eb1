"""BVH reading plus forward kinematics of every frame: mocapbench against bvhio 1.5.4.

Both read the same file and produce the global position of every joint in every frame
(bvhio: ``readAsHierarchy`` then ``loadPose(frame)`` and ``PositionWorld`` per joint, its
documented way to get world positions). Reported: best of N wall times and the ratio; then
mocapbench's throughput in MB/s on a large synthetic file (>= 50 MB).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from benchmarks import best_of
from mocapbench.motion.bvh import format_bvh, read_bvh, read_bvh_positions
from mocapbench.motion.take import Take

REPO = Path(__file__).resolve().parents[1]
FIXTURE = REPO.parent / "shared/fixtures/bvh/bandai-namco/dataset-2/dataset-2_walk_normal_001.bvh"


def ours(path: Path) -> np.ndarray:
    return read_bvh_positions(path)[1]


def bvhio_positions(path: Path) -> np.ndarray:
    import bvhio

    root = bvhio.readAsHierarchy(str(path))
    layout = [joint for joint, _, _ in root.layout()]
    frames = len(root.Keyframes)
    out = np.empty((frames, len(layout), 3))
    for frame in range(frames):
        root.loadPose(frame)
        out[frame] = [tuple(joint.PositionWorld) for joint in layout]
    return out


def tiled(take: Take, repeats: int) -> Take:
    """A long take made of ``repeats`` copies of ``take`` (for a large-file throughput test)."""
    n = take.n_frames * repeats

    def tile(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else np.concatenate([a] * repeats)

    return Take(
        skeleton=take.skeleton,
        time=np.arange(n) / take.rate_hz,
        frame=np.arange(n),
        root_position=tile(take.root_position),  # type: ignore[arg-type]
        rotation=tile(take.rotation),  # type: ignore[arg-type]
        valid=tile(take.valid),  # type: ignore[arg-type]
        meta=take.meta,
        local_translation=tile(take.local_translation),
    )


def main(argv: list[str]) -> None:
    if not FIXTURE.exists():
        print(f"skipped: fixture {FIXTURE} not found (../shared/fixtures)")
        return
    size_mb = FIXTURE.stat().st_size / 1e6
    take = read_bvh(FIXTURE)
    t_ours = best_of(10, lambda: ours(FIXTURE))
    t_bvhio = best_of(2, lambda: bvhio_positions(FIXTURE))
    print(
        f"file: {FIXTURE.name} ({size_mb:.2f} MB, {take.n_frames} frames, "
        f"{take.skeleton.n_joints} joints, 6 channels each)"
    )
    print("| reader + FK of all frames | wall (best) | frames/s |")
    print("|---|---|---|")
    print(f"| mocapbench | {t_ours * 1e3:.1f} ms | {take.n_frames / t_ours:,.0f} |")
    print(f"| bvhio 1.5.4 | {t_bvhio * 1e3:.1f} ms | {take.n_frames / t_bvhio:,.0f} |")
    print(f"\nratio bvhio / mocapbench: **{t_bvhio / t_ours:.0f}x**")

    with tempfile.TemporaryDirectory() as tmp:
        big = Path(tmp) / "large.bvh"
        big.write_text(format_bvh(tiled(take, 160)))
        big_mb = big.stat().st_size / 1e6
        t_big = best_of(3, lambda: ours(big))
        frames = take.n_frames * 160
        print(
            f"\nlarge synthetic file: {big_mb:.0f} MB, {frames:,} frames: "
            f"read + FK {t_big:.2f} s = **{big_mb / t_big:.0f} MB/s**"
        )
