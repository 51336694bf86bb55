"""`pldt-bench datasets …`: list, show, build, verify and import datasets.

Thin on purpose: every command parses its arguments and calls :mod:`pldt_bench.data.cache`.
:func:`register` adds the ``datasets`` command to the top-level parser; each sub-command sets
``func`` (``func(args) -> int`` exit code). Errors are :class:`~pldt_bench.errors.BenchError`
s, printed as one line by the top-level CLI.
"""

from __future__ import annotations

import argparse
from typing import Any

from pldt_bench.catalog.datasets import DatasetSpec, dataset_registry
from pldt_bench.cli.common import ANY_SEED, count, one_line, print_json
from pldt_bench.data import cache, sources
from pldt_bench.errors import BenchError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``datasets`` with ``list``, ``show``, ``build``, ``verify``, ``record``, ``table``,
    ``import``."""
    p = subparsers.add_parser(
        "datasets",
        help="list, show, build, verify and import offline datasets",
        description="Offline datasets: the cards in datasets/*.toml and the local cache "
        "($PLDT_BENCH_HOME/datasets). Nothing is ever downloaded.",
    )
    sub = p.add_subparsers(dest="datasets_command", metavar="COMMAND", required=True)

    q = sub.add_parser("list", help="every dataset card and whether it is in the cache")
    q.add_argument("--json", action="store_true", help="print JSON instead of a table")
    q.set_defaults(func=_list)

    q = sub.add_parser("show", help="one card, and the cached data's provenance if built")
    q.add_argument("id", metavar="ID", help="dataset id (hopper-medium-v0) or task id")
    q.add_argument("--json", action="store_true", help="print JSON instead of text")
    q.set_defaults(func=_show)

    q = sub.add_parser(
        "build",
        help="build a dataset into the cache (no-op when present)",
        description="Generate a dataset from its card (or read the user's files a card names) "
        "into the cache. A dataset already in the cache is left alone unless --force.",
    )
    q.add_argument("id", metavar="ID", help="dataset id or task id")
    q.add_argument("--force", action="store_true", help="rebuild even when it is in the cache")
    q.add_argument(
        "--accept-checksum", action="store_true",
        help="keep data whose checksum is not the card's (another machine's floating point); "
        "recorded in its provenance and reported by verify",
    )  # fmt: skip
    q.add_argument(
        "--quiet", "--no-progress", dest="quiet", action="store_true", help="no progress bars"
    )
    q.set_defaults(func=_build)

    q = sub.add_parser(
        "verify",
        help="re-read a cached dataset and check its checksums",
        description="Check the cached data against the checksum stored with it, its Minari "
        "copy and the checksum its card pins.",
    )
    q.add_argument("id", metavar="ID", help="dataset id or task id")
    q.add_argument(
        "--slice", action="store_true",
        help="instead, regenerate the card's slice (seconds, no cache) and compare it with the "
        "card's slice_checksum: does this machine make the card's data?",
    )  # fmt: skip
    q.add_argument("--json", action="store_true", help="print JSON instead of text")
    q.set_defaults(func=_verify)

    q = sub.add_parser(
        "record",
        help="measure built datasets into datasets/builds.json (--pin: and their cards)",
        description="Read datasets built in the cache and record, in datasets/builds.json, "
        "their checksum, size, episode returns and normalised score, and their last build's "
        "wall time and machine. --pin also writes the checksum, and the checksum of a "
        "regenerated slice, into each card. Then `datasets table --write`.",
    )
    q.add_argument("ids", metavar="ID", nargs="*", help="dataset or task ids")
    q.add_argument("--all-built", action="store_true", help="every dataset built from its card")
    q.add_argument("--pin", action="store_true", help="write the checksums into the cards")
    q.set_defaults(func=_record)

    q = sub.add_parser(
        "table",
        help="print (--write: rewrite) datasets/README.md's per-dataset table",
        description="Render the per-dataset table of datasets/README.md from the cards, "
        "datasets/builds.json and the shipped policies' metadata.",
    )
    q.add_argument("--write", action="store_true", help="rewrite datasets/README.md's table")
    q.set_defaults(func=_table)

    q = sub.add_parser(
        "import",
        help="point a task at data you already have (D4RL, Minari, DQN-replay)",
        description="Convert a D4RL hdf5 file, a Minari dataset or a DQN-replay folder into the "
        "cache under a task's dataset id, checked against the task's spaces. The origin is "
        "recorded and shown by `datasets show`.",
    )
    q.add_argument("id", metavar="ID", help="dataset id or task id (hopper-medium)")
    src = q.add_mutually_exclusive_group(required=True)
    src.add_argument("--from-d4rl", metavar="FILE", help="a D4RL hdf5 file")
    src.add_argument(
        "--from-minari", metavar="ID_OR_DIR",
        help="a Minari id in $MINARI_DATASETS_PATH (mujoco/hopper/medium-v0) or a dataset folder",
    )  # fmt: skip
    src.add_argument(
        "--from-dqn-replay", metavar="DIR",
        help="a DQN-replay game folder (<Game>/1/replay_logs), sampled with DT's 1%% protocol",
    )  # fmt: skip
    q.add_argument("--n-steps", type=count(1), help="DQN-replay: transitions to sample (DT's 500k)")
    q.add_argument("--seed", type=ANY_SEED, help="DQN-replay: sampling seed (card's)")
    q.add_argument("--force", action="store_true", help="replace a dataset already in the cache")
    q.add_argument(
        "--quiet", "--no-progress", dest="quiet", action="store_true", help="no progress bars"
    )
    q.set_defaults(func=_import)


# ---------------------------------------------------------------------------- commands
def _status(spec: DatasetSpec) -> tuple[str, dict[str, Any] | None]:
    try:
        info = cache.entry_info(spec.id)
    except BenchError as exc:  # one damaged entry must not hide the others from `list`
        return f"unreadable ({one_line(exc)})", None
    if info is None:
        if spec.generated:
            return "not built", None
        if spec.minari_id and sources.find_minari(spec.minari_id) is not None:
            return "not built (found in the Minari store)", None
        return "needs files (see `datasets show`)", None
    origin = str(info["metadata"].get("origin", "card"))
    return ("built" if origin == "card" else f"imported ({origin.split(':', 1)[-1]})"), info


def _card_dict(spec: DatasetSpec) -> dict[str, Any]:
    return {
        "id": spec.id, "task": spec.task, "source": spec.source, "recipe": spec.recipe,
        "policies": list(spec.policies), "components": list(spec.components),
        "n_steps": spec.n_steps, "seed": spec.seed, "params": dict(spec.params),
        "minari_id": spec.minari_id, "d4rl_file": spec.d4rl_file, "checksum": spec.checksum,
        "description": spec.description, "differences": spec.differences,
        "card_file": spec.card_file,
    }  # fmt: skip


def _cached_dict(info: dict[str, Any] | None) -> dict[str, Any] | None:
    """What the cache holds (the data a task trains on), kept apart from the card's fields:
    for imported data the card's size, seed and pinned checksum do not describe it."""
    if info is None:
        return None
    meta = info["metadata"]
    return {
        "origin": str(meta.get("origin", "card")), "checksum": info["checksum"],
        "n_steps": meta.get("n_steps"), "n_episodes": meta.get("n_episodes"),
        "bytes": info["bytes"], "has_minari": info["has_minari"], "path": info["path"],
    }  # fmt: skip


def _list(args: argparse.Namespace) -> int:
    rows = []
    for spec in dataset_registry():
        status, info = _status(spec)
        rows.append({**_card_dict(spec), "status": status, "cached": _cached_dict(info),
                     "bytes": info["bytes"] if info else None})  # fmt: skip
    if args.json:
        print_json(rows, indent=1)
        return 0
    width = max(len(r["id"]) for r in rows)
    print(f"{'dataset':<{width}}  {'source':<22} {'steps':>9}  status")
    for r in rows:
        how = r["source"] if r["source"] != "generated" else f"generated/{r['recipe']}"
        cached = r["cached"]
        if cached is not None and cached["origin"] != "card":  # the imported data's, not the card's
            how = cached["origin"]
            steps = f"{cached['n_steps']:,}" if isinstance(cached["n_steps"], int) else "?"
        else:
            steps = f"{r['n_steps']:,}" if r["n_steps"] else "all"
        size = f", {r['bytes'] / 2**20:.0f} MiB" if r["bytes"] else ""
        print(f"{r['id']:<{width}}  {how:<22} {steps:>9}  {r['status']}{size}")
    print(f"cache: {cache.cache_root()}")
    return 0


def _show(args: argparse.Namespace) -> int:
    spec, task = cache.resolve(args.id)
    status, info = _status(spec)
    out = {**_card_dict(spec), "status": status, "path": str(cache.dataset_dir(spec.id))}
    cached = _cached_dict(info)
    if info is not None:
        meta = info["metadata"]
        out.update(
            built_checksum=info["checksum"], bytes=info["bytes"], has_minari=info["has_minari"],
            origin=meta.get("origin"), n_steps_built=meta.get("n_steps"),
            n_episodes=meta.get("n_episodes"), provenance=meta, cached=cached,
        )  # fmt: skip
    if args.json:
        print_json(out, indent=1, default=str)
        return 0
    imported = cached is not None and cached["origin"] != "card"
    print(f"card {spec.id} ({spec.card_file})" + (
        ": describes the data `datasets build` makes, NOT the imported data below"
        if imported else ""))  # fmt: skip
    for key in ("id", "task", "source", "recipe", "policies", "components", "n_steps", "seed",
                "params", "minari_id", "d4rl_file", "checksum", "description", "differences",
                "status", "path"):  # fmt: skip
        value = out[key]
        if key == "n_steps" and not value:
            value = "all the source holds"
        if value in (None, [], {}, "") or (key == "seed" and not spec.generated and not value):
            continue
        label = "pinned" if key == "checksum" else key
        print(f"  {label:<12} {value}")
    if info is not None and cached is not None:
        who = f"task {task.id} trains on" if task is not None else "cached data"
        print(f"{who} ({'imported: ' + cached['origin'] if imported else 'built from the card'}):")
        n_steps, n_eps = cached["n_steps"], cached["n_episodes"]
        size = (f"{n_steps:,} steps in {n_eps:,} episodes" if isinstance(n_steps, int)
                and isinstance(n_eps, int) else "size not recorded")  # fmt: skip
        print(f"  {'data':<12} {size}, {info['bytes'] / 2**20:.1f} MiB")
        same = "" if not spec.checksum else (
            " (the card's pin)" if info["checksum"] == spec.checksum else " (NOT the card's pin)")  # fmt: skip
        print(f"  {'checksum':<12} {info['checksum']}{same}")
        prov = out["provenance"]
        for key in ("git_revision", "versions", "policies", "path"):
            if prov.get(key):
                print(f"  {key:<12} {prov[key]}")
    return 0


def _build(args: argparse.Namespace) -> int:
    spec, _ = cache.resolve(args.id)
    present = cache.is_built(spec.id)
    ep = cache.build_dataset(spec.id, force=args.force, progress=not args.quiet,
                             accept_checksum=args.accept_checksum)  # fmt: skip
    verb = "already in the cache" if present and not args.force else "built"
    record = cache.build_record(spec.id) if verb == "built" else None
    took = f" in {record['wall_s']:.0f} s" if record else ""
    checksum = ep.checksum()  # of the data just built or loaded, never a stored value
    pinned = ""
    if spec.checksum:
        pinned = ", as the card pins" if checksum == spec.checksum else (
            f", NOT the card's {spec.checksum} (accepted)")  # fmt: skip
    print(f"{spec.id}: {verb}{took}: {ep.n_steps:,} steps, {ep.n_episodes:,} episodes, "
          f"{checksum}{pinned}")  # fmt: skip
    return 0


def _verify(args: argparse.Namespace) -> int:
    if args.slice:
        sl = cache.check_slice(args.id)
        if args.json:
            print_json({**sl.__dict__, "ok": True}, indent=1)
        else:
            print(f"{sl.dataset_id}: ok, its recipe run for {sl.n_steps:,} steps (card's seed "
                  f"and params) took {sl.wall_s:.1f} s and gave the card's slice checksum "
                  f"({sl.checksum})")  # fmt: skip
        return 0
    report = cache.verify(args.id)
    if args.json:
        print_json({**report.__dict__, "ok": True}, indent=1)
        return 0
    if report.origin != "card":
        pinned = f"imported ({report.origin.split(':', 1)[-1]}), not made from the card" + (
            "" if not report.pinned else (
                "; the same data as the card pins" if report.checksum == report.pinned
                else f"; NOT the card's pinned {report.pinned}"))  # fmt: skip
    elif report.matches_card:
        pinned = "matches the card"
    elif report.matches_card is False:
        pinned = f"NOT the card's {report.pinned}: built with --accept-checksum"
    else:
        pinned = "not pinned in the card yet"
    minari = ", Minari copy matches" if report.minari_checked else ""
    print(f"{report.dataset_id}: ok ({report.n_steps:,} steps, {report.n_episodes:,} episodes, "
          f"{report.checksum}, {pinned}{minari})")  # fmt: skip
    return 0


def _record(args: argparse.Namespace) -> int:
    from pldt_bench.data import measured

    ids = list(args.ids)
    if args.all_built:
        ids += [
            s.id
            for s in dataset_registry()
            if s.generated
            and cache.is_built(s.id)
            and (cache.entry_info(s.id) or {}).get("metadata", {}).get("origin") == "card"
        ]
    if not ids:
        raise BenchError("name the datasets to record (or --all-built)")
    out = measured.record(dict.fromkeys(ids), pin=args.pin)
    for did, rec in out.items():
        wall = f", built in {rec['wall_s']:.0f} s" if rec.get("wall_s") is not None else ""
        norm = f" ({rec['normalised_mean']:.1f})" if "normalised_mean" in rec else ""
        print(f"{did}: {rec['n_steps']:,} steps, {rec['n_episodes']:,} episodes, return "
              f"{rec['return_mean']:.1f} ± {rec['return_std']:.1f}{norm}{wall}, "
              f"{rec['checksum']}{', pinned in its card' if args.pin else ''}")  # fmt: skip
    print(f"recorded in {measured.builds_path()}")
    return 0


def _table(args: argparse.Namespace) -> int:
    from pldt_bench.data import measured

    if args.write:
        print(f"rewrote the table of {measured.write_readme()}")
    else:
        print(measured.render())
    return 0


def _import(args: argparse.Namespace) -> int:
    ep = cache.import_dataset(
        args.id, d4rl=args.from_d4rl, minari=args.from_minari, dqn_replay=args.from_dqn_replay,
        n_steps=args.n_steps, seed=args.seed, force=args.force, progress=not args.quiet,
    )  # fmt: skip
    spec, _ = cache.resolve(args.id)
    print(f"{spec.id}: imported {ep.n_steps:,} steps, {ep.n_episodes:,} episodes into "
          f"{cache.dataset_dir(spec.id)} ({ep.checksum()})")  # fmt: skip
    return 0
