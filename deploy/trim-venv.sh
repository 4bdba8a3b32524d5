#!/bin/sh
# Remove from an installed venv what no Trepang process loads, to keep the images small:
# pip and setuptools (an image installs nothing at run time); pymavlink's generated dialects
# but ardupilotmega (the one the gateway and the simulator speak) and all (what mavutil loads
# when imported; each generated dialect is self-contained), and its XML definitions;
# zstandard's second (cffi) backend; the packages' own test suites. (Stripping the extensions'
# symbols would save ~30 MB more, but it breaks the libraries auditwheel patched.)
#   deploy/trim-venv.sh VENV
set -eu
venv="$1"
site="$(echo "$venv"/lib/python3*/site-packages)"
"$venv/bin/python" -m pip uninstall --quiet --yes pip setuptools
dialects="$site/pymavlink/dialects"
for version in v10 v20; do
    find "$dialects/$version" -maxdepth 1 -type f ! -name __init__.py ! -name ardupilotmega.py ! -name all.py -delete
    find "$dialects/$version/__pycache__" -type f ! -name "__init__.*" ! -name "ardupilotmega.*" ! -name "all.*" \
        -delete
done
rm -rf "$site/pymavlink/message_definitions" "$site"/zstandard/_cffi.*.so
find "$site" -depth -type d -name tests \( -path "*/numpy/*" -o -path "*/pymavlink/*" \) -exec rm -rf {} +
