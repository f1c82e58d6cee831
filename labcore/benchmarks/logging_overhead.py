"""What recording a rollout for the viewers costs: one 150-step Meta-World episode with and without logging.

    python -m labcore.benchmarks.logging_overhead [--env metaworld/bin-picking-v3] [--repeats 5] [--out FILE.json]

Three versions of the same seeded episode of the noisy scripted expert (noise
0.1), in one process, interleaved, medians of ``--repeats``:

* plain: :func:`labcore.sim.rollouts.run_episode`, nothing recorded;
* capture: the same with ``MjData.xpos / xquat`` copied after every step
  (:class:`labcore.viz.mujoco_geometry.PoseRecorder`);
* capture + Rerun: also the static scene (every visual geom, meshes included),
  the body poses on the ``step`` and ``sim_time`` timelines, the end-effector
  path and the per-step series, written to an ``.rrd`` file.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    from labcore.core.atomic import write_json_atomic
    from labcore.sim.replay import logging_overhead

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="metaworld/bin-picking-v3")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    result = logging_overhead(args.env, args.steps, args.repeats)
    m = result["median_s"]
    print(f"one {args.steps}-step episode of {args.env}, median of {args.repeats}:")
    print(f"  plain rollout:            {m['plain'] * 1000:8.1f} ms")
    print(f"  with pose capture:        {m['capture'] * 1000:8.1f} ms  ratio {result['ratio_capture']:.2f}x")
    print(f"  with capture + Rerun rrd: {m['capture_and_rerun'] * 1000:8.1f} ms  ratio {result['ratio_capture_and_rerun']:.2f}x")
    if args.out:
        result["command"] = f"python -m labcore.benchmarks.logging_overhead --env {args.env} --repeats {args.repeats} --out {args.out}"
        write_json_atomic(args.out, result)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
