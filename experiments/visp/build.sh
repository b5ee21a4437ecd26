#!/usr/bin/env bash
# Builds experiments/visp/ibvs_loop (ViSP 3.5 from Debian: apt-get install
# libvisp-vs-dev libvisp-robot-dev libvisp-vision-dev). Usage: build.sh OUT_BINARY
# Exit 3 (with the reason on stderr) where ViSP's headers are not installed.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
out="${1:-$here/ibvs_loop}"
inc=""
for d in /usr/include/x86_64-linux-gnu /usr/include/aarch64-linux-gnu /usr/include /usr/local/include; do
  if [ -f "$d/visp3/vs/vpServo.h" ]; then inc="$d"; break; fi
done
if [ -z "$inc" ]; then
  echo "ViSP is not installed (no visp3/vs/vpServo.h): apt-get install libvisp-vs-dev libvisp-robot-dev libvisp-vision-dev" >&2
  exit 3
fi
# ViSP's headers include OpenCV's where ViSP was built with it (Debian's is).
extra=""
for d in /usr/include/opencv4 /usr/local/include/opencv4; do
  if [ -d "$d" ]; then extra="-I$d"; break; fi
done
${CXX:-g++} -O2 -std=c++17 -I"$inc" $extra "$here/ibvs_loop.cpp" -o "$out" \
  -lvisp_vs -lvisp_robot -lvisp_vision -lvisp_visual_features -lvisp_core
echo "$out"
