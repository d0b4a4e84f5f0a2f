#!/usr/bin/env bash
# The windowed examples in a real window under Xvfb (lavapipe renders into it), driven as a
# person would. Each example opens its window, runs a few seconds and saves a screenshot of the
# window through Bevy's screenshot API (`--screenshot`: it exits non-zero on a blank one).
# tumor_resection is driven with real X input events (xdotool): pick the scalpel, lower it,
# drag across the organ with the left button held, pick the forceps, lower them onto the top
# piece, grasp, lift; `--check` makes it exit non-zero unless the organ was cut into pieces and
# the grasped tissue rose at least 1 cm.
#
# Usage: .ci/windowed.sh BIN_DIR OUT_DIR   (BIN_DIR holds the built example binaries)
set -euo pipefail
bin="$1"
out="$2"
mkdir -p "$out"
export DISPLAY="${EFG_XVFB_DISPLAY:-:99}"
Xvfb "$DISPLAY" -screen 0 1600x900x24 -nolisten tcp >/dev/null 2>&1 &
xvfb=$!
trap 'kill $xvfb 2>/dev/null || true' EXIT
for _ in $(seq 50); do xdpyinfo >/dev/null 2>&1 && break; sleep 0.2; done

# the window of an example, once it has one (its title starts with "bevy_efg")
window_of() {
  local pid=$1
  for _ in $(seq 300); do
    if ! kill -0 "$pid" 2>/dev/null; then return 1; fi
    local w
    w=$(xdotool search --onlyvisible --name "$2" 2>/dev/null | head -1 || true)
    if [ -n "$w" ]; then echo "$w"; return 0; fi
    sleep 0.5
  done
  return 1
}

for ex in ${EFG_WINDOWED_EXAMPLES-torus_cut beam_accuracy}; do
  echo "-- $ex, windowed"
  timeout 300 "$bin/$ex" --seconds 12 --screenshot --out "$out" --cells 3000
done

echo "-- tumor_resection, windowed, driven by xdotool"
# EFG_RESECTION_ARGS: more of the example's options (split into words on purpose)
# shellcheck disable=SC2086
timeout 300 "$bin/tumor_resection" --screenshot --check --out "$out" --cells 3000 ${EFG_RESECTION_ARGS:-} &
app=$!
w=$(window_of $app "tumour resection") || { wait $app; exit 1; }
sleep 8 # the organ is built and settles
# Input goes through XTEST, as a real device's would: xdotool's `--window` on a key or button
# sends a synthetic event (XSendEvent), which winit (XInput2) never sees for buttons. The window
# has the focus (there is no window manager to take it).
xdotool windowfocus --sync "$w" || true
key() { xdotool keydown "$1"; sleep "$2"; xdotool keyup "$1"; }
# The tools go where the cursor points at the organ's mid-height (5 cm); with the default camera
# and a 1280x720 window, world x = 7 cm (the organ's end) is at (692, 385) and the tumour's
# centre x = 10.5 cm at (730, 396). Slow frames (lavapipe, ~2 fps here) advance time by at most
# 0.25 s each (3.75 cm of tool travel at 0.15 m/s), so the keys are held long enough for the
# lowest position at ~1 fps too (the converged solve and the table's held nodes make frames
# slower; measured: at 5 s the scalpel stopped at 3.25 cm, above the organ's bottom): the
# scalpel's and the forceps' down keys are held 10 s, the lift 4 s. After the cut
# the piece with the tumour slumps away from the blade: the forceps go to (790, 415), over it.
# The scalpel over the organ's end, left button held, lowered through the organ to the table.
xdotool mousemove --window "$w" 692 385
xdotool key 1
sleep 1
xdotool mousedown 1
key s 10
xdotool mouseup 1
sleep 1
key w 3 # out of the way
# The forceps over the tumour, lowered onto the table, closed, lifted.
xdotool mousemove --window "$w" 790 415
xdotool key 2
sleep 1
key s 10
xdotool mousedown 1
sleep 1
key w 4
sleep 2
xdotool mouseup 1
xdotool key Escape
wait $app
