"""Run-to-run repeatability of a scene on one device, and what the read-out mode adds to it: the
scene through `warp-tumbler simulate` twice with the synchronous read-out and once with the
asynchronous one, then every dataset of the files compared (the volatile wall clocks left out).
If sync-vs-sync is as far apart as sync-vs-async, the difference is the device's unordered atomics
(the liquid's spreading and reductions on CUDA), not the read-out; if sync-vs-sync is exact and
async is not, the asynchronous read-out changes the run.

    python benchmarks/readout_repeat.py test_liquid_tiny --duration 0.04 --device cuda:0 [--deterministic]

With --deterministic every run uses `simulate --deterministic` (Warp's run-to-run deterministic
mode for the liquid kernels): then both pairs should agree exactly on CUDA too.

Prints, per pair, each dataset that differs with its largest difference and largest magnitude.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from warp_tumbler.cli import main as cli
from warp_tumbler.output import dataset_difference, run_file_contents


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scene", help="built-in scene name or TOML path")
    p.add_argument("--duration", type=float, default=None, help="[s] (default: the scene's)")
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--deterministic", action="store_true", help="pass --deterministic to every run")
    args = p.parse_args()
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for tag, mode in (("sync 1", "sync"), ("sync 2", "sync"), ("async", "async")):
            out = Path(tmp) / f"{tag.replace(' ', '')}.h5"
            command = ["simulate", args.scene, "--device", args.device, "--out", str(out), "--quiet", "--readout", mode]
            if args.duration is not None:
                command += ["--duration", str(args.duration)]
            if args.deterministic:
                command.append("--deterministic")
            if cli(command) != 0:
                raise SystemExit(f"readout_repeat: the {tag} run failed")
            runs[tag] = run_file_contents(out)[0]
    mode = ", deterministic" if args.deterministic else ""
    print(f"{args.scene} on {args.device}{mode}, {args.duration or 'its own'} s: datasets that differ")
    for first, second in (("sync 1", "sync 2"), ("sync 1", "async")):
        a, b = runs[first], runs[second]
        differing = 0
        for name in sorted(a):
            difference = dataset_difference(a[name], b[name])
            if difference is None:
                if a[name][0] != b[name][0]:
                    differing += 1
                    print(f"  {first} vs {second}: {name} differs")
            elif difference[0] > 0.0:
                differing += 1
                print(f"  {first} vs {second}: {name}: max |difference| {difference[0]:.3g} of max {difference[1]:.3g} "
                      f"({difference[0] / max(difference[1], 1e-30):.2g})")
        print(f"{first} vs {second}: {differing} of {len(a)} datasets differ")


if __name__ == "__main__":
    main()
