#!/usr/bin/env bash
# Debian packages the Python stack needs on a bare machine (checked on a minimal Debian 12):
#   libusb-1.0-0  for `import open3d`
#   libegl1 libgl1 libopengl0  for pymeshlab (without libopengl0 it imports but loads no filters)
#   g++, ninja-build, python3-dev  for the fused grid kernels (stages/nerf/kernels, built at install)
set -eu
missing=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib 'libusb-1.0.so.0' || missing+=(libusb-1.0-0)
have_lib 'libEGL.so.1' || missing+=(libegl1)
have_lib 'libGL.so.1' || missing+=(libgl1)
have_lib 'libOpenGL.so.0' || missing+=(libopengl0)
command -v g++ >/dev/null || missing+=(g++)
command -v ninja >/dev/null || missing+=(ninja-build)
${PYTHON3:-python3} -c 'import os, sysconfig; raise SystemExit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))' \
  || missing+=(python3-dev)
[ ${#missing[@]} -eq 0 ] && exit 0
echo "installing Debian packages: ${missing[*]}"
if [ "$(id -u)" = 0 ]; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
elif command -v sudo >/dev/null; then
  sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
else
  echo "missing system packages: ${missing[*]}; install them with: apt-get install ${missing[*]}" >&2
  exit 1
fi
