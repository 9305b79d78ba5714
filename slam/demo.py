"""`make demo` / `fildslam demo`: the embedded default, end to end, with nothing downloaded.

Renders the synthetic revisit town (stereo + LiDAR, exact ground truth and loop labels) in
the KITTI layout, runs stereo VO + FILD++ + loop poses + iSAM2 over it, and reports the
drift correction and the detector's recall at 100 % precision.
"""

from __future__ import annotations

import contextlib
import io
import json
import time
from pathlib import Path

from slam.config import SlamConfig
from slam.run import format_summary, run_sequence


def ensure_world(root: Path, frames: int, seed: int, quiet: bool = False,
                 size: tuple[int, int] | None = None, revisit_shift_m: float = 0.0) -> Path:
    """Render the synthetic world into `root` unless the same one is already there; size:
    (W, H) of its images (default the town's 640x192); revisit_shift_m: the revisit driven in
    another lane (SyntheticConfig)."""
    from slam.datasets.synthetic import synth_command
    from slam.run_folder import atomic_write_text

    stamp = root / "synth_params.json"
    params = ({"frames": frames, "seed": seed} | ({} if size is None else {"size": list(size)})
              | ({"revisit_shift_m": revisit_shift_m} if revisit_shift_m else {}))
    if stamp.is_file() and json.loads(stamp.read_text()) == params:
        if not quiet:
            print(f"using the synthetic world already rendered in {root}")
        return root
    options = ({} if size is None else {"width": size[0], "height": size[1]}) | (
        {"revisit_shift_m": revisit_shift_m} if revisit_shift_m else {})
    if quiet:
        with contextlib.redirect_stdout(io.StringIO()):
            synth_command(root, frames=frames, seed=seed, progress=False, **options)
    else:
        synth_command(root, frames=frames, seed=seed, **options)
    atomic_write_text(stamp, json.dumps(params))
    return root


def run_demo(out: str | Path = "runs/demo", frames: int = 600, seed: int = 0,
             overwrite: bool = False, observer=None, quiet: bool = False) -> dict:
    """Render (or reuse) the world in out/world and run on it; `overwrite` replaces an
    earlier demo's outputs in `out` (refused otherwise, before any rendering); `observer`
    as in `run_sequence` (the live view); `quiet`: no progress and no summary printed."""
    from slam.run_folder import prepare_run_folder

    out = Path(out)
    t0 = time.perf_counter()
    prepare_run_folder(out, overwrite)
    world = ensure_world(out / "world", frames, seed, quiet)
    render_s = round(time.perf_counter() - t0, 3)
    config = SlamConfig()
    summary = run_sequence("kitti", world, out, config=config, sequence="00",
                           observer=observer, progress=False if quiet else None,
                           dataset_name=f"synthetic revisit town ({frames} frames, seed {seed})",
                           command="demo", summary_extra={
                               "demo": {"frames": frames, "seed": seed, "world": str(world),
                                        "render_s": render_s}})
    if quiet:
        return summary
    print()
    print("fildslam demo: synthetic revisit town, stereo VO + FILD++ + iSAM2")
    print(format_summary(summary))
    print(f"wall time: {time.perf_counter() - t0:.0f} s; outputs in {out} "
          "(see docs/outputs.md: trajectory.png, ate_along_path.png, pr_curve.png, "
          "similarity.png, timing.png, loops.csv, summary.json)")
    return summary
