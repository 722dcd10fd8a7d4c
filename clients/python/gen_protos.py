"""Generate the Python protobuf and gRPC code of radarmap.v1 into radarmap_client/v1/.

Usage (from anywhere; paths are relative to this file)::

    python clients/python/gen_protos.py          # regenerate in place
    python clients/python/gen_protos.py --check  # regenerate into a temp dir, fail on any diff

protoc (from grpcio-tools) writes ``radarmap/v1/*_pb2.py`` whose imports say
``from radarmap.v1 import ...``; the project package ``radarmap`` would hide that namespace, so
the files are moved into ``radarmap_client/v1/`` and those imports rewritten to
``from radarmap_client.v1 import ...``. The generated code checks the protobuf runtime version
at import: keep grpcio-tools, grpcio and protobuf pinned together (clients/python/pyproject.toml).
"""

from __future__ import annotations

import argparse
import difflib
import re
import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTO_ROOT = HERE.parent.parent / "protos"
PACKAGE_DIR = HERE / "radarmap_client" / "v1"
PROTO_PACKAGE = "radarmap/v1"
INIT = '"""Generated protobuf and gRPC code of radarmap.v1 (do not edit: gen_protos.py)."""\n'
_IMPORT = re.compile(r"^from radarmap\.v1 import ", re.MULTILINE)


def generate(out_dir: Path) -> list[Path]:
    """Run protoc into ``out_dir`` and return the files written (relative paths)."""
    from grpc_tools import protoc  # the generator is a dev dependency only

    protos = sorted(
        str(p.relative_to(PROTO_ROOT)) for p in (PROTO_ROOT / PROTO_PACKAGE).glob("*.proto")
    )
    if not protos:
        raise SystemExit(f"no .proto files under {PROTO_ROOT / PROTO_PACKAGE}")
    with tempfile.TemporaryDirectory() as raw:
        include = Path(protoc.__file__).resolve().parent / "_proto"
        args = [
            "grpc_tools.protoc",
            f"-I{PROTO_ROOT}",
            f"-I{include}",
            f"--python_out={raw}",
            f"--pyi_out={raw}",
            f"--grpc_python_out={raw}",
            *protos,
        ]
        if protoc.main(args) != 0:
            raise SystemExit("protoc failed")
        out_dir.mkdir(parents=True, exist_ok=True)
        written = []
        for src in sorted((Path(raw) / PROTO_PACKAGE).iterdir()):
            text = _IMPORT.sub("from radarmap_client.v1 import ", src.read_text())
            (out_dir / src.name).write_text(text)
            written.append(Path(src.name))
        (out_dir / "__init__.py").write_text(INIT)
        written.append(Path("__init__.py"))
    return written


def check() -> int:
    """Regenerate into a temp dir and compare with the checked-in files; 1 on any difference."""
    with tempfile.TemporaryDirectory() as tmp:
        fresh = Path(tmp)
        names = {p.name for p in generate(fresh)}
        current = {
            p.name for p in PACKAGE_DIR.glob("*") if p.is_file() and p.suffix in {".py", ".pyi"}
        }
        failed = False
        for name in sorted(names | current):
            a, b = PACKAGE_DIR / name, fresh / name
            if not a.exists() or not b.exists():
                print(f"{name}: {'missing' if not a.exists() else 'stale (no longer generated)'}")
                failed = True
                continue
            if a.read_text() != b.read_text():
                failed = True
                diff = difflib.unified_diff(
                    a.read_text().splitlines(True), b.read_text().splitlines(True), str(a), str(b)
                )
                sys.stdout.writelines(list(diff)[:40])
        if failed:
            print("generated code is out of date: run python clients/python/gen_protos.py")
            return 1
    print("generated code is up to date")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="fail if the checked-in code differs")
    args = parser.parse_args(argv)
    if args.check:
        return check()
    if PACKAGE_DIR.exists():
        for old in PACKAGE_DIR.glob("*.py*"):
            old.unlink()
        shutil.rmtree(PACKAGE_DIR / "__pycache__", ignore_errors=True)
    for name in generate(PACKAGE_DIR):
        print(f"wrote {PACKAGE_DIR / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
