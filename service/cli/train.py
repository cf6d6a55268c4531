"""`pickbrain train`: train the original agent with SAC (`service.agent.sac`), or export a trained actor.

    pickbrain train --episodes 6000 --seed 1 --run sac-s1            # writes runs/train/sac-s1/
    pickbrain train --run sac-v2-sign-s1 --seed 1 --episodes 8000 --eval-every 2 --eval-scenes 25 --obs-extension approach \
        --scenes runs/pool-train --eval-sets runs/pool-train runs/pool-val \
        --val-sets runs/pool-val data/scenes-v2/experience    # the shipped actor's run (models/MODEL_CARD.md)
    pickbrain train --episodes 6000 --run sac-s1 --resume runs/train/sac-s1/ckpt-01200.pt
    pickbrain train --export runs/train/sac-s1/best-actor.pt -o models/actor.pt

Every field of `service.agent.sac.Args` is a flag (underscores as dashes; booleans also as --no-...);
`--help` lists them with their defaults. `--scenes` is the training split (demonstrations and episodes);
`--no-approach-choice` gives the demonstrator the fixed -x approach of the v1 actor's run (models/actor-v1.pt).
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect


def _field_docs(cls) -> dict[str, str]:
    """The string literal after each field of a dataclass (its attribute docstring)."""
    body = ast.parse(inspect.getsource(cls)).body[0].body
    docs = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
            docs[a.target.id] = str(b.value.value)
    return docs


def _add_args(p) -> None:
    from service.agent.sac import Args

    docs = _field_docs(Args)
    for f in dataclasses.fields(Args):
        if f.name == "extra":
            continue
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        help_ = f"{docs.get(f.name, '')} (default: %(default)s)"
        if isinstance(default, bool):
            p.add_argument(flag, default=default, action=argparse.BooleanOptionalAction, help=help_)
        elif isinstance(default, tuple):
            p.add_argument(flag, default=default, nargs="+", type=type(default[0]) if default else str, help=help_)
        else:
            p.add_argument(flag, default=default, type=type(default), help=help_)


def run(args) -> int:
    if args.export:
        from service.agent.sac import export

        pt, meta = export(args.export, args.output)
        print(f"wrote {pt} and {meta}")
        return 0
    from service.agent.sac import Args, train

    names = {f.name for f in dataclasses.fields(Args)} - {"extra"}
    values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in vars(args).items() if k in names}
    print(f"run directory: {train(Args(**values), resume=args.resume)}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("train", help="train the original agent (SAC) or export a trained actor",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--resume", default=None, metavar="CKPT", help="continue training from a checkpoint")
    p.add_argument("--export", default=None, metavar="CKPT",
                   help="instead of training, write this checkpoint's actor (ckpt-XXXXX.pt or *-actor.pt) to -o")
    p.add_argument("-o", "--output", default="models/actor.pt", help="where --export writes (default: %(default)s)")
    _add_args(p)
    p.set_defaults(func=run)
