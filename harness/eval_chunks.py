"""An evaluation cut into chunks of episodes that run anywhere (`harness.backend`) and give, merged,
the records of one stream of episodes, episode by episode.

Which episode comes next depends on the seed's episode stream alone, never on how earlier episodes
went (`sim.task.LiveLineReach.stream_position`). The driver walks the stream without simulating
(`skip_episode`: about 3 ms an episode of paper, 80 ms of liveline, whose scenes cost more to
draw) and hands each chunk the stream's position at its first episode, while the chunks already
handed out run. Scenes are numbered over the whole run, as one stream numbers them.

With a parts folder, each finished chunk is written there atomically and a later call with the same
set-up reuses it: a killed evaluation resumes. A folder from another set-up is refused.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hotstick.harness.backend import Backend, Runner
from hotstick.harness.parts import chunk_length, open_parts, write_part
from hotstick.learn.evaluate import EpisodeRecord, scene_number
from hotstick.sim.episodes import EpisodeSource
from hotstick.sim.task import LiveLineReach, Outcome, TaskConfig

EVAL_CHUNK_EPISODES = 50
"""Episodes per chunk: the unit of parallel work and of resumption."""

ChunkRunner = Callable[[Any, dict, int], list[EpisodeRecord]]
"""(set-up, stream position, episodes) -> the records of that many episodes from there; a
module-level function, so that it can be sent to a worker process or a Ray task."""


def record_to_dict(r: EpisodeRecord) -> dict:
    return {**dataclasses.asdict(r), "outcome": int(r.outcome)}


def record_from_dict(d: dict) -> EpisodeRecord:
    return EpisodeRecord(**{**d, "outcome": Outcome(d["outcome"])})


def _load_parts(parts_dir: Path, meta: dict, episodes: int, size: int) -> dict[int, list[EpisodeRecord]]:
    done = {}
    for part in open_parts(parts_dir, meta, "evaluation"):
        if len(part["records"]) == chunk_length(episodes, part["chunk"], size):
            done[part["chunk"]] = [record_from_dict(d) for d in part["records"]]
    return done


def evaluate_in_chunks(
    run_chunk: ChunkRunner,
    setup: Any,
    source: EpisodeSource,
    seed: int,
    episodes: int,
    backend: Backend,
    *,
    chunk_size: int = EVAL_CHUNK_EPISODES,
    progress: Callable[[int], None] | None = None,
    parts_dir: Path | None = None,
    meta: dict | None = None,
) -> list[EpisodeRecord]:
    """The records of `episodes` episodes of `source` drawn with `seed`, as `run_chunk(setup, ...)`
    gives them chunk by chunk on `backend`. `meta` (JSON-able) is what a parts folder must match."""
    n_chunks = math.ceil(episodes / chunk_size)
    done = _load_parts(parts_dir, meta or {}, episodes, chunk_size) if parts_dir is not None else {}
    finished = sum(len(v) for k, v in done.items() if k < n_chunks)
    if progress and finished:
        progress(finished)
    scene_of: list[int] = []  # each episode's scene, numbered over the run
    walker = LiveLineReach(source, TaskConfig(), random=seed)
    scenes: list = []

    chunk_ids: list[int] = []  # the chunk of each call handed to the runner, in order

    def calls():
        # Walk the stream; hand out a chunk as soon as its start is known (the chunks before it run).
        for chunk in range(n_chunks):
            position = walker.stream_position()
            n = chunk_length(episodes, chunk, chunk_size)
            for _ in range(n):
                scene_of.append(scene_number(scenes, walker.skip_episode()))
            if chunk not in done:
                chunk_ids.append(chunk)
                yield setup, position, n

    with Runner(backend) as runner:
        for i, records in runner.map_unordered(run_chunk, calls()):
            chunk = chunk_ids[i]
            done[chunk] = records
            if parts_dir is not None:
                write_part(parts_dir, chunk, {"chunk": chunk, "records": [record_to_dict(r) for r in records]})
            finished += len(records)
            if progress:
                progress(finished)
    merged = [r for k in range(n_chunks) for r in done[k]]
    return [dataclasses.replace(r, scene=s) for r, s in zip(merged, scene_of, strict=True)]
