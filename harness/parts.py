"""A folder of finished pieces of a long run (verification or evaluation chunks), so that a killed
run resumes: `meta.json` says what run the pieces belong to, and each piece is one JSON file
written atomically (a kill leaves a piece whole or absent, never half written)."""

from __future__ import annotations

import json
from pathlib import Path

from hotstick.core.io import atomic_write_text


def chunk_length(total: int, chunk: int, size: int) -> int:
    """How many of `total` items chunk number `chunk` of a run cut into chunks of `size` holds."""
    return max(0, min(size, total - chunk * size))


def open_parts(parts_dir: Path, meta: dict, what: str) -> list[dict]:
    """The pieces already in `parts_dir` (created if missing) of the run `meta` describes. ValueError
    naming what differs when the folder holds pieces of another `what` (a different set-up)."""
    parts_dir.mkdir(parents=True, exist_ok=True)
    meta_path = parts_dir / "meta.json"
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        if old != meta:
            diff = ", ".join(
                f"{k} {old.get(k)!r} -> {meta.get(k)!r}" for k in {**old, **meta} if old.get(k) != meta.get(k)
            )
            raise ValueError(
                f"{parts_dir} holds chunks of a different {what} ({diff}); remove it or use another --json"
            )
    else:
        atomic_write_text(meta_path, json.dumps(meta, indent=1))
    return [json.loads(f.read_text()) for f in sorted(parts_dir.glob("chunk-*.json"))]


def write_part(parts_dir: Path, chunk: int, part: dict) -> None:
    """Keep one finished piece."""
    atomic_write_text(parts_dir / f"chunk-{chunk:05d}.json", json.dumps(part))
