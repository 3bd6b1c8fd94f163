"""Job-array shards of a sweep: which chunks shard I of N runs, and how missing chunks are named.

Shards are numbered 1..N (as ``--shard I/N`` and SLURM's ``--array=1-N``).
Chunk ``c`` (0-based, as in ``DIR/chunks/NNNNNN``) belongs to shard
``c % N + 1``: round robin rather than contiguous blocks, because neighbouring
chunks hold neighbouring gains, and with ``dt = "auto"`` their cost varies along
the grid; dealing them out keeps the shards' run times alike.
"""

from __future__ import annotations

from ...errors import InputError


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` -> (I, N) with 1 <= I <= N; InputError naming ``--shard`` otherwise."""
    try:
        i, n = (int(p) for p in str(text).split("/"))
    except ValueError:
        raise InputError(f"--shard {text!r}: expected I/N with whole numbers, e.g. --shard 2/8") from None
    if not 1 <= i <= n:
        raise InputError(f"--shard {text!r}: need 1 <= I <= N (shards are numbered from 1)")
    return i, n


def shard_of(chunk: int, n_shards: int) -> int:
    """The shard (1..N) that runs chunk ``chunk``."""
    return chunk % n_shards + 1


def shard_chunks(n_chunks: int, shard: int, n_shards: int) -> list[int]:
    """The chunks of shard ``shard`` of ``n_shards``, ascending."""
    return list(range(shard - 1, n_chunks, n_shards))


def describe_missing(missing, n_shards: int | None, limit: int = 12) -> str:
    """``"shard 2/3 missing chunks 1, 4; shard 3/3 missing chunk 2"`` (or the chunks alone without shards)."""

    def chunks(cs):
        cs = sorted(cs)
        more = f", ... ({len(cs)} in all)" if len(cs) > limit else ""
        return f"chunk{'s' if len(cs) > 1 else ''} " + ", ".join(map(str, cs[:limit])) + more

    if not n_shards:
        return f"missing {chunks(missing)}"
    by_shard: dict[int, list[int]] = {}
    for c in missing:
        by_shard.setdefault(shard_of(c, n_shards), []).append(c)
    return "; ".join(f"shard {s}/{n_shards} missing {chunks(cs)}" for s, cs in sorted(by_shard.items()))
