"""Sub-command ``dataset`` with ``validate`` and ``synth``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import NeedleIdError

__all__ = ["add_parsers"]


def _cmd_validate(args: argparse.Namespace) -> int:
    from ..data import validate_dataset

    report = validate_dataset(args.dir)
    print(report.format())
    return 0 if report.ok else 2


def _cmd_synth(args: argparse.Namespace) -> int:
    try:
        from ..data.rig import synthesize_dataset
    except ModuleNotFoundError as exc:
        if exc.name is not None and exc.name.startswith("needle_id.data.rig"):
            raise NeedleIdError("dataset synth is not available: needle_id.data.rig is not installed") from None
        raise
    from ..data import validate_dataset

    truth = Path(args.truth)
    if not truth.is_file():
        raise NeedleIdError(f"{truth}: truth file not found")
    import sys
    import time

    t0 = time.perf_counter()
    print(f"synthesizing {args.out} from {truth} (seed {args.seed}); the demo takes about 2 min ...",
          file=sys.stderr, flush=True)
    from tqdm import tqdm

    with tqdm(desc=f"synth {Path(args.out).name}", unit="experiment", file=sys.stderr) as bar:
        def tick(exp_id: str, done: int, total: int) -> None:
            bar.total = total
            bar.set_postfix_str(exp_id)
            bar.update(done - bar.n)

        synthesize_dataset(truth, Path(args.out), seed=args.seed, progress=tick)
    print(f"synthesized in {time.perf_counter() - t0:.0f} s; validating ...", file=sys.stderr, flush=True)
    report = validate_dataset(args.out)
    print(f"wrote {args.out}")
    print(report.format())
    return 0 if report.ok else 2


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register ``dataset validate`` and ``dataset synth``."""
    p = sub.add_parser("dataset", help="validate raw datasets, synthesize virtual-rig datasets",
                       description="Work with raw dataset folders (docs/datasets.md).")
    dsub = p.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND")
    dsub.required = True

    v = dsub.add_parser("validate", help="check a dataset folder and print a summary",
                        description=("Load every experiment and file of a dataset, print the summary, "
                                     "errors and warnings; exit 0 when there are no errors, 2 otherwise."))
    v.add_argument("dir", metavar="DIR", help="dataset folder (holding manifest.toml)")
    v.set_defaults(func=_cmd_validate)

    s = dsub.add_parser("synth", help="write a virtual-rig dataset from a ground-truth file",
                        description="Synthesize a raw dataset with the virtual rig, then validate it.")
    s.add_argument("--truth", required=True, metavar="TRUTH.toml", help="ground-truth parameters")
    s.add_argument("--out", required=True, metavar="DIR", help="output dataset folder")
    s.add_argument("--seed", type=int, default=1, metavar="N",
                   help="random seed (default: %(default)s, the seed of the bundled demo dataset)")
    s.set_defaults(func=_cmd_synth)
