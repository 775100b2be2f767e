#!/usr/bin/env bash
# The peer baseline lives in its own virtual environment, never in the project's dependencies.
# nerfstudio's nerfacto builds torchmetrics' LPIPS at construction, which downloads AlexNet weights;
# offline that kills ns-train, so the bench venv gets a sitecustomize.py that swaps that one class
# for a no-op (LPIPS is not a figure we report for it; PSNR is computed by our own code on its renders).
set -euo pipefail
VENV=${1:-bench/.venv-ns}
test -x "$VENV/bin/python" || python3 -m venv "$VENV"
"$VENV/bin/pip" install -q --upgrade pip
"$VENV/bin/pip" install -q "nerfstudio==1.1.5"
# torchvision on PyPI is built against PyPI's (CUDA) torch build; the CPU-only torch wheel that this
# machine's pip configuration prefers cannot load torchvision's operators (libc10_cuda.so missing), so
# the bench venv takes PyPI's own torch (it runs on the CPU when there is no GPU)
env -u PIP_FIND_LINKS "$VENV/bin/pip" install --isolated --cert /etc/ssl/certs/ca-certificates.crt -q "torch==2.13.0"
SITE=$("$VENV/bin/python" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
cp bench/ns_sitecustomize.py "$SITE/sitecustomize.py"
"$VENV/bin/python" -c "import nerfstudio, torch; print('nerfstudio ready, torch', torch.__version__)"
touch "$VENV/.installed"
