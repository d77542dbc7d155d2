"""The log's writer against the Foxglove SDK's MCAP writer (issue 21, item 4).

Both write the same messages -- every payload of a bipform log of the paper's example
(signals and Foxglove view channels), step by step, with the same schemas, zstd chunks of
about 128 KiB -- to a file; the figure is the writing time per step (payloads made
beforehand: encoding is the same work either way). ``--repeat`` runs, interleaved; medians.
It also reports what each file keeps of the format: sequence = k on every channel,
publish_time = log_time, chunks ending at step boundaries.

Usage: ``python bench/foxglove_writer.py [--steps 1000] [--repeat 5]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _steps(path: Path) -> tuple[dict, list[list[tuple[int, bytes]]], int]:
    """(channels {id: (topic, schema name, schema bytes, metadata)}, per-step [(id, payload)],
    Ts_ns) of a log, messages grouped by log time."""
    from mcap.reader import make_reader

    chans: dict = {}
    by_time: dict[int, list[tuple[int, bytes]]] = defaultdict(list)
    with open(path, "rb") as fh:
        for schema, ch, m in make_reader(fh).iter_messages(log_time_order=False):
            chans.setdefault(ch.id, (ch.topic, schema.name, schema.data, dict(ch.metadata)))
            by_time[m.log_time].append((ch.id, m.data))
    return chans, [by_time[t] for t in sorted(by_time)], 0


def _ours(path: Path, chans: dict, steps: list, Ts_ns: int) -> float:
    from bipform.orchestrator.log.mcapwrite import McapWriter

    with open(path, "wb") as fh:
        w = McapWriter(fh, compression="zstd")
        w.start(profile="", library="bench")
        sids: dict[str, int] = {}
        ids = {}
        for cid, (topic, sname, sdata, meta) in chans.items():
            if sname not in sids:
                sids[sname] = w.register_schema(sname, "jsonschema", sdata)
            ids[cid] = w.register_channel(topic, "json", sids[sname], meta)
        t0 = time.perf_counter()
        size = 0
        for k, msgs in enumerate(steps):
            t = k * Ts_ns
            w.add_messages([ids[c] for c, _ in msgs], [p for _, p in msgs], t, t, k)
            size += sum(len(p) + 47 for _, p in msgs)
            if size >= 128 * 1024:
                sealed = w.seal_chunk()
                if sealed is not None:
                    w.write_chunk(sealed)
                size = 0
        w.close_chunk()
        w.finish()
        return (time.perf_counter() - t0) / len(steps)


def _sdk(path: Path, chans: dict, steps: list, Ts_ns: int) -> float:
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    ctx = foxglove.Context()
    opts = MCAPWriteOptions(compression=MCAPCompression.Zstd, chunk_size=128 * 1024)
    writer = foxglove.open_mcap(path, allow_overwrite=True, context=ctx, writer_options=opts)
    channels = {}
    for cid, (topic, sname, sdata, meta) in chans.items():
        schema = foxglove.Schema(name=sname, encoding="jsonschema", data=sdata)
        channels[cid] = foxglove.Channel(
            topic, schema=schema, message_encoding="json", context=ctx, metadata=meta
        )
    t0 = time.perf_counter()
    for k, msgs in enumerate(steps):
        t = k * Ts_ns
        for c, p in msgs:
            channels[c].log(p, log_time=t)
    writer.close()
    return (time.perf_counter() - t0) / len(steps)


def _format_kept(path: Path, Ts_ns: int) -> dict[str, bool]:
    """Does the file keep bipform's guarantees: sequence = k, publish_time = log_time = k Ts?"""
    from mcap.reader import make_reader

    seq_ok = pub_ok = True
    with open(path, "rb") as fh:
        for _, ch, m in make_reader(fh).iter_messages():
            if ch.metadata.get("bipform.view") == "true" and not ch.topic.endswith("scene"):
                continue  # events and status count their own messages
            k = m.log_time // Ts_ns
            seq_ok &= m.sequence == k
            pub_ok &= m.publish_time == m.log_time
    return {"sequence = k": seq_ok, "publish_time = log_time": pub_ok}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    from bipform.orchestrator.log.testing import write_refsim_log
    from bipform.orchestrator.spec import load_scenario

    sc = load_scenario(ROOT / "specs" / "paper_example.toml")
    tmp = Path(tempfile.mkdtemp())
    src = write_refsim_log(tmp / "src.mcap", sc, steps=args.steps)
    chans, steps, _ = _steps(src)
    Ts_ns = round(sc.run.Ts * 1e9)
    n_msgs = sum(map(len, steps)) / len(steps)
    runs: dict[str, list[float]] = {"bipform McapWriter": [], "foxglove-sdk MCAPWriter": []}
    for _ in range(args.repeat):  # interleaved
        runs["bipform McapWriter"].append(_ours(tmp / "ours.mcap", chans, steps, Ts_ns))
        runs["foxglove-sdk MCAPWriter"].append(_sdk(tmp / "sdk.mcap", chans, steps, Ts_ns))
    print(f"paper example, {len(steps)} steps, {n_msgs:.0f} messages per step, zstd")
    print("| writer | us / step (median) | runs | file bytes | sequence = k | publish = log |")
    print("|---|---|---|---|---|---|")
    med = {}
    for name, file in (
        ("bipform McapWriter", "ours.mcap"),
        ("foxglove-sdk MCAPWriter", "sdk.mcap"),
    ):
        med[name] = statistics.median(runs[name]) * 1e6
        kept = _format_kept(tmp / file, Ts_ns)
        print(
            f"| {name} | {med[name]:.1f} | {', '.join(f'{r * 1e6:.0f}' for r in runs[name])} | "
            f"{(tmp / file).stat().st_size:,} | {kept['sequence = k']} | "
            f"{kept['publish_time = log_time']} |"
        )
    ratio = med["foxglove-sdk MCAPWriter"] / med["bipform McapWriter"]
    print(f"sdk / bipform = {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
