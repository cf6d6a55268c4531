"""`pickbrain openapi [-o openapi/openapi.json] [--check]`: write (or compare) the service's OpenAPI document.

tests/test_openapi.py fails when the committed file differs from what the code generates."""
from __future__ import annotations

import json
import sys
from pathlib import Path

DEFAULT_PATH = Path(__file__).resolve().parents[2] / "openapi" / "openapi.json"


def generate() -> str:
    """The OpenAPI document as formatted JSON text (no server, store or pool is started)."""
    from service.api.app import create_app
    from service.api.settings import Settings

    app = create_app(Settings(pool_size=1, database_url="sqlite://"))
    return json.dumps(app.openapi(), indent=2, sort_keys=False, ensure_ascii=False) + "\n"


def run(args) -> int:
    text = generate()
    path = Path(args.output)
    if args.check:
        if not path.exists() or path.read_text() != text:
            print(f"{path} is stale: run `pickbrain openapi`", file=sys.stderr)
            return 1
        print(f"{path} is up to date")
        return 0
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    print(f"wrote {path}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("openapi", help="write the OpenAPI document of the HTTP service")
    p.add_argument("-o", "--output", default=str(DEFAULT_PATH))
    p.add_argument("--check", action="store_true", help="exit 1 if the file differs from the generated one")
    p.set_defaults(func=run)
