"""Run at the end of an image build: every service module the image is for imports, and the
lean image holds the lean-process rule (no torch is imported; none is even installed).

    python3 deploy/check-image.py lean|ml
"""

import importlib
import importlib.util
import sys

from shared.registry import discover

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
