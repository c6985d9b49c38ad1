#!/usr/bin/env bash
# `make screenshot`: record an instructive trial and render it headless to docs/trial.png.
#
# Trial K of the default batch at rho = +0.9 is one where the independence interface
# collides and the oracle (and empirical, robust) do not. Find others with
#   composim closedloop --trials 3000 --rho=0.9 --interface independence,oracle --out DIR
# and the trials.parquet it writes.
#
# usage: bash viz/screenshot.sh [K] [OUT.png]       (env: MODE=xvfb|headless, SIZE=WxH)
# MODE defaults to xvfb when xvfb-run exists: on a busy machine `rerun --headless` can take
# its screenshot before the recording has loaded (empty views, "Loading...").
# needs: mesa-vulkan-drivers libvulkan1 (headless); xvfb xauth libxkbcommon-x11-0 (xvfb)
set -euo pipefail
cd "$(dirname "$0")/.."
K=${1:-40}
PNG=${2:-docs/trial.png}
MODE=${MODE:-$(command -v xvfb-run >/dev/null && echo xvfb || echo headless)}
SIZE=${SIZE:-1600x900}
BIN=${BIN:-.venv/bin}
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
RRD=$WORK/trial.rrd
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then  # the viewer warns without one
  export XDG_RUNTIME_DIR=$WORK/xdg && mkdir -m 700 "$XDG_RUNTIME_DIR"
fi

"$BIN/composim" trial --rho 0.9 --interface all --index "$K" --rrd "$RRD" >/dev/null
mkdir -p "$(dirname "$PNG")"
TMP_PNG=$WORK/shot.png
# --new: never hand the file to a viewer already running (it would exit 0 with no PNG);
# --bind 127.0.0.1: the viewer's gRPC server listens on loopback only.
ARGS=(--new --bind 127.0.0.1 --window-size "$SIZE" --screenshot-to "$TMP_PNG" "$RRD")
if [ "$MODE" = headless ]; then
  RUST_LOG=error timeout 120 "$BIN/rerun" --headless "${ARGS[@]}"
else
  # a screen much larger than the window: the pointer (at the screen's centre) stays
  # outside it, so no hover tooltip lands in the picture
  RUST_LOG=error timeout 120 xvfb-run -a -s "-screen 0 7680x4320x24" "$BIN/rerun" "${ARGS[@]}"
fi
test -s "$TMP_PNG" || { echo "screenshot.sh: no PNG written" >&2; exit 1; }
mv "$TMP_PNG" "$PNG"
echo "wrote $PNG (trial $K, rho +0.9)"
