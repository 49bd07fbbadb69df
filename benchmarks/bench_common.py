"""What every benchmark script shares: one JSON line per case, printed and optionally appended."""

from __future__ import annotations

import json

import warp as wp


def emit(result: dict, out: str | None):
    """Print `result` as 'RESULT {...}' and append it to the JSON-lines file `out` if given."""
    line = json.dumps(result)
    print("RESULT " + line, flush=True)
    if out:
        with open(out, "a") as f:
            f.write(line + "\n")


def replay(device, body):
    """A callable that replays ``body`` captured as a graph (CUDA), or runs it (CPU)."""
    if not device.is_cuda:
        return body
    with wp.ScopedCapture(device) as capture:
        body()
    graph = capture.graph
    return lambda: wp.capture_launch(graph)
