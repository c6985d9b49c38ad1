#!/usr/bin/env bash
# `make screenshot`: render composim's recordings headless in the real viewer, at 1600x900
# (SIZE) and, for the trials, at 1280x720 (SMALL) too: the layout holds from one to the other.
#
#   docs/trial_start.png, docs/trial.png, docs/trial_end.png
#       trial K (default 40) at rho = +0.9, all the paper's interfaces, at its first step,
#       at the step whose move collided (independence collides, the oracle does not) and
#       at its end; the interfaces differ in stop steps (21 to 29);
#   docs/trial_timeout.png
#       trial 744 at rho = -0.9, alpha 0.001, at most 45 steps, all six interfaces: four
#       time out, two collide, at step 25;
#   docs/trial_1280x720.png, docs/trial_timeout_1280x720.png
#       the same two pictures in a 1280x720 window;
#   docs/closedloop.png, docs/openloop.png, docs/sensitivity.png
#       the recordings of `composim paper --quick`, each on its default tab;
#   docs/scene_diagonal.png, docs/scene_intersection.png
#       scene trials at rho = +0.9 (diagonal trial 61, intersection trial 35), at the step
#       whose move collided (independence is hit, the oracle is not);
#   docs/scene_crosswalk_1280x720.png
#       crosswalk trial 179 at rho = +0.9 in a 1280x720 window, at its collision step.
#
# Trial K of the default batch at rho = +0.9 is one where the independence interface
# collides and the oracle (and empirical, robust) do not. Find others with
#   composim closedloop --trials 3000 --rho=0.9 --interface independence,oracle --out DIR
# and the trials.parquet it writes.
#
# usage: bash viz/screenshot.sh [K] [OUT_DIR]   (env: SIZE=WxH, SMALL=WxH, MODE=xvfb|headless)
# One viewer (its server on 127.0.0.1 only) opens each file in turn; a small client
# (rerun.experimental.ViewerClient) moves its time cursor and takes each screenshot once
# the file has loaded. MODE=headless runs the viewer without a window (no X server).
# needs: xvfb xauth mesa-vulkan-drivers libvulkan1 libxkbcommon-x11-0 (see the Makefile)
set -euo pipefail
cd "$(dirname "$0")/.."
K=${1:-40}
OUT=${2:-docs}
SIZE=${SIZE:-1600x900}
SMALL=${SMALL:-1280x720}
MODE=${MODE:-$(command -v xvfb-run >/dev/null && echo xvfb || echo headless)}
BIN=${BIN:-.venv/bin}
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then  # the viewer warns without one
  export XDG_RUNTIME_DIR=$WORK/xdg && mkdir -m 700 "$XDG_RUNTIME_DIR"
fi
mkdir -p "$OUT"

"$BIN/composim" trial --rho 0.9 --interface paper --index "$K" --rrd "$WORK/trial.rrd" >/dev/null
"$BIN/composim" trial --rho=-0.9 --alpha 0.001 --max-steps 45 --index 744 \
  --interface independence,empirical,oracle,robust,conformal,budget:0.5 \
  --rrd "$WORK/timeout.rrd" >/dev/null
"$BIN/composim" paper --quick --quiet --out "$WORK/paper" >/dev/null
for scene in diagonal:61 intersection:35 crosswalk:179 regimes-crossing:373; do
  "$BIN/composim" trial --scene "${scene%%:*}" --rho 0.9 --index "${scene##*:}" \
    --rrd "$WORK/scene_${scene%%:*}.rrd" --format json >"$WORK/scene_${scene%%:*}.json"
done
R=$WORK/paper/recordings

cat >"$WORK/shoot.py" <<'PY'
"""Open each recording in one viewer, set its time cursor, and save a screenshot."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

from rerun.experimental import ViewerClient

from viz.recordings.readback import RecordingData

rerun, size, mode, work, k, out, r, which = sys.argv[1:9]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def trial_steps(path: str) -> dict[str, int]:
    """first step, the first collision's step and the end step of a trial recording."""
    rec = RecordingData(path)
    outcomes = [json.loads(v) for v in rec.properties["outcome"].values()]
    collisions = [o["first_collision_step"] for o in outcomes if o["collided"]]
    end = int(rec.scalars("/risk/alpha")[0].max()) + 1  # the end row, one past the last step
    return {"start": 0, "collision": min(collisions, default=end // 2), "end": end}


def scene_collision(name: str) -> int:
    """The first collision's step in a scene trial (`composim trial --scene --format json`)."""
    with open(f"{work}/scene_{name}.json") as f:
        outcomes = [i["outcome"] for i in json.load(f)["interfaces"].values()]
    return min(o["first_collision_step"] for o in outcomes if o["collided"])


steps = trial_steps(f"{work}/trial.rrd")
timeout = trial_steps(f"{work}/timeout.rrd")
if which == "small":
    shots = [
        (f"{work}/trial.rrd", steps["collision"], f"{out}/trial_{size}.png"),
        (f"{work}/timeout.rrd", timeout["collision"], f"{out}/trial_timeout_{size}.png"),
        (f"{work}/scene_crosswalk.rrd", scene_collision("crosswalk"),
         f"{out}/scene_crosswalk_{size}.png"),
    ]
else:
    shots = [
        (f"{work}/trial.rrd", steps["start"], f"{out}/trial_start.png"),
        (f"{work}/trial.rrd", steps["collision"], f"{out}/trial.png"),
        (f"{work}/trial.rrd", steps["end"], f"{out}/trial_end.png"),
        (f"{work}/timeout.rrd", timeout["end"], f"{out}/trial_timeout.png"),
        (f"{r}/closedloop.rrd", None, f"{out}/closedloop.png"),
        (f"{r}/openloop.rrd", None, f"{out}/openloop.png"),
        (f"{r}/sensitivity.rrd", None, f"{out}/sensitivity.png"),
        (f"{work}/scene_diagonal.rrd", scene_collision("diagonal"), f"{out}/scene_diagonal.png"),
        (f"{work}/scene_intersection.rrd", scene_collision("intersection"),
         f"{out}/scene_intersection.png"),
        (f"{work}/scene_regimes-crossing.rrd", 14, f"{out}/pipeline_trial.png"),  # rain from 12
    ]
port = free_port()
command = [rerun, "--bind", "127.0.0.1", "--port", str(port), "--window-size", size]
if mode == "headless":
    command.append("--headless")
env = dict(os.environ, RUST_LOG="error")
viewer = subprocess.Popen(command, env=env, start_new_session=True, stderr=subprocess.DEVNULL)
try:
    client = None
    for _ in range(240):  # the viewer takes a few seconds to start on a CPU renderer
        try:
            client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
            client.get_state()
            break
        except Exception:
            client = None
            time.sleep(0.25)
    if client is None:
        sys.exit("screenshot.sh: the viewer did not start")
    time.sleep(6.0)  # its "listening on ..." notice fades before the first picture
    opened = None
    for path, step, png in shots:
        if path != opened:
            if opened is not None:
                client.close("all")
            client.open(path)
            for _ in range(240):
                state = client.get_state()
                if not state.loading and state.recordings and state.recordings[0].timelines:
                    break
                time.sleep(0.25)
            opened = path
        if step is not None:
            client.set_time("step", sequence=step, play_state="paused")
        time.sleep(1.5)  # let the views settle on the new time
        with open(png, "wb") as f:
            f.write(client.take_screenshot())
        print(f"wrote {png}" + ("" if step is None else f" (step {step})"))
finally:
    try:
        os.killpg(viewer.pid, signal.SIGTERM)  # the viewer this script started, and its child
    except ProcessLookupError:
        pass
    viewer.wait(timeout=20)
PY

shoot() {  # shoot SIZE WHICH
  local args=("$BIN/rerun" "$1" "$MODE" "$WORK" "$K" "$OUT" "$R" "$2")
  if [ "$MODE" = xvfb ]; then
    # a screen much larger than the window: the pointer (at the screen's centre) stays
    # outside it, so no hover tooltip lands in the picture
    timeout 600 xvfb-run -a -s "-screen 0 7680x4320x24" "$BIN/python" "$WORK/shoot.py" "${args[@]}"
  else
    timeout 600 "$BIN/python" "$WORK/shoot.py" "${args[@]}"
  fi
}
shoot "$SIZE" all
shoot "$SMALL" small
