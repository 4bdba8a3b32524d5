"""Run at the end of an image build: Trepang's source is compiled where it lies (a .pyc names
its source's path, so it is compiled in place, not in the build stage), every service module
the image is for imports, and the lean image holds the lean-process rule (no torch is
imported; none is even installed).

    python3 deploy/check-image.py lean|ml
"""

import compileall
import importlib
import importlib.util
import sys
import sysconfig

if not compileall.compile_dir(sysconfig.get_paths()["purelib"], quiet=1, workers=0):
    sys.exit("check-image: the installed source does not compile")

from shared.registry import discover  # noqa: E402  (after compiling: its .pyc is written too)

kind = sys.argv[1]
specs = [s for s in discover().values() if kind == "ml" or not s.uses_torch]
for spec in specs:
    importlib.import_module(spec.module)
if kind == "lean":
    if "torch" in sys.modules or importlib.util.find_spec("torch") is not None:
        sys.exit("check-image: torch is in the lean image")
else:
    import torch
    import torchvision

    print(f"check-image: torch {torch.__version__}, torchvision {torchvision.__version__}")
print(f"check-image ({kind}): {', '.join(s.name for s in specs)} import")
