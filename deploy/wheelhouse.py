"""The wheelhouse the container images install from (`make images` runs it).

The image builds use no package index: every wheel they install is downloaded here, on
the host, with ``deploy/constraints.txt`` (the versions of ``.venv``) as pip's
constraints, so the images run the same wheels as the tests:

* ``deploy/wheelhouse/lean/`` — pyproject's ``dependencies`` and the build backend
  (setuptools): the lean ``trepang`` image, with no torch;
* ``deploy/wheelhouse/ml/`` — the ``ml`` extra (torch, torchvision) and whatever they
  need beyond the lean set: the ``trepang-torch`` layer of the ``trepang-ml`` image.

Only wheels are taken (``--only-binary=:all:``): the images have no compiler. pip keeps
files already there, so a second run only checks. ``--lock`` rewrites the constraints
from the running interpreter's environment (``.venv/bin/python deploy/wheelhouse.py --lock``).

    python deploy/wheelhouse.py [--out deploy/wheelhouse] [--platform manylinux2014_aarch64]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONSTRAINTS = REPO / "deploy" / "constraints.txt"
CONSTRAINTS_HEADER = """\
# The exact versions of .venv, which the container images install: the images run the same
# wheels as the tests (deploy/wheelhouse.py downloads them with this as pip's constraints).
# After a change to pyproject.toml's pins, regenerate it (a test compares the two):
#   python deploy/wheelhouse.py --lock
"""


def project_requirements(pyproject: Path = REPO / "pyproject.toml") -> tuple[list[str], list[str], list[str]]:
    """(runtime dependencies, the ml extra, the build requirements) as pyproject declares them."""
    data = tomllib.loads(pyproject.read_text())
    return (list(data["project"]["dependencies"]), list(data["project"]["optional-dependencies"]["ml"]),
            list(data["build-system"]["requires"]))


def read_constraints(path: Path = CONSTRAINTS) -> dict[str, str]:
    """``{normalised name: version}`` of a pip constraints file of ``name==version`` lines."""
    pins = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, version = line.partition("==")
            pins[normalise(name)] = version.strip()
    return pins


def normalise(name: str) -> str:
    return name.strip().lower().replace("_", "-").replace(".", "-")


def pip_download(requirements: list[str], dest: Path, platform: str | None) -> None:
    dest.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--only-binary=:all:", "--disable-pip-version-check",
           "-d", str(dest), "-c", str(CONSTRAINTS)]
    if platform:
        cmd += ["--platform", platform, "--python-version", "3.11", "--implementation", "cp"]
    print(f"[wheelhouse] {dest.relative_to(REPO) if dest.is_relative_to(REPO) else dest}: "
          f"{' '.join(requirements)}", flush=True)
    result = subprocess.run(cmd + requirements)
    if result.returncode != 0:
        raise SystemExit(f"wheelhouse: pip download failed ({result.returncode}); a package index or "
                         "pip's find-links must hold these wheels")


def resolved(requirements: list[str], folders: list[Path], platform: str | None) -> set[str]:
    """The file names of the wheels pip installs for ``requirements`` from ``folders`` alone."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        cmd = [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--no-index",
               "--disable-pip-version-check", "--quiet", "--report", str(report), "-c", str(CONSTRAINTS)]
        for folder in folders:
            cmd += ["--find-links", str(folder)]
        if platform:
            cmd += ["--platform", platform, "--python-version", "3.11", "--implementation", "cp",
                    "--only-binary=:all:", "--target", str(Path(tmp) / "target")]
        subprocess.run(cmd + requirements, check=True)
        return {Path(item["download_info"]["url"]).name for item in json.loads(report.read_text())["install"]}


def keep_only(folder: Path, names: set[str]) -> None:
    """Delete the wheels of ``folder`` not in ``names`` (left by an earlier set of pins)."""
    for wheel in folder.glob("*.whl"):
        if wheel.name not in names:
            print(f"[wheelhouse] {folder.name}/{wheel.name}: not needed now, removed")
            wheel.unlink()


def build(out: Path, platform: str | None) -> None:
    runtime, ml, build_requires = project_requirements()
    lean_dir, ml_dir = out / "lean", out / "ml"
    pip_download(runtime + build_requires, lean_dir, platform)
    pip_download(ml, ml_dir, platform)
    lean = resolved(runtime, [lean_dir], platform) | resolved(build_requires, [lean_dir], platform)
    keep_only(lean_dir, lean)
    # the ml layer holds only what the lean layer lacks (numpy, typing-extensions ... are there already)
    keep_only(ml_dir, resolved(runtime + ml, [lean_dir, ml_dir], platform) - lean)
    for folder in (lean_dir, ml_dir):
        wheels = list(folder.glob("*.whl"))
        size = sum(w.stat().st_size for w in wheels) / 2**20
        print(f"[wheelhouse] {folder}: {len(wheels)} wheels, {size:.0f} MB", flush=True)


def lock() -> None:
    """Write the constraints from this interpreter's environment (the tests' .venv)."""
    freeze = subprocess.run([sys.executable, "-m", "pip", "freeze", "--exclude-editable", "--all"],
                            check=True, capture_output=True, text=True).stdout
    lines = [line for line in freeze.splitlines() if line and not line.startswith(("pip==", "-e "))]
    CONSTRAINTS.write_text(CONSTRAINTS_HEADER + "\n".join(sorted(lines, key=str.lower)) + "\n")
    print(f"[wheelhouse] {CONSTRAINTS}: {len(lines)} pins from {sys.executable}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "deploy" / "wheelhouse",
                        help="where the lean/ and ml/ folders go (default deploy/wheelhouse, git-ignored)")
    parser.add_argument("--platform", help="pip platform tag of another architecture, e.g. "
                        "manylinux2014_aarch64 for a 64-bit Raspberry Pi running BlueOS (default: this machine)")
    parser.add_argument("--lock", action="store_true", help="rewrite deploy/constraints.txt from this "
                        "interpreter's environment instead")
    args = parser.parse_args(argv)
    if args.lock:
        lock()
    else:
        build(args.out.resolve(), args.platform)
    return 0


if __name__ == "__main__":
    sys.exit(main())
