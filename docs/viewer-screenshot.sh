#!/bin/bash
# usage: docs/viewer-screenshot.sh RRD OUTPREFIX [WAIT_S] [DISPLAY_NUM]   (run with the venv's python3 on PATH)
# Needs: apt-get install xvfb mesa-vulkan-drivers libvulkan1 imagemagick
# Renders the real rerun viewer under Xvfb (software Vulkan: Mesa lavapipe) and grabs screenshots.
# Key trick: Xvfb "-extension Composite" -> no 32-bit ARGB visual, so winit makes a 24-bit window;
# with the ARGB visual lavapipe's software WSI presents nothing (all-black screen).
RRD=$1; OUT=$2; WAIT=${3:-30}; DNUM=${4:-99}
STATE=$(mktemp -d)
BIN=${RERUN_BIN:-$(python3 -c 'import rerun_cli, os; print(os.path.join(os.path.dirname(rerun_cli.__file__), "rerun"))')}  # the real binary (bin/rerun is a python wrapper that forks it)
Xvfb :$DNUM -screen 0 1600x1000x24 -nolisten tcp -extension Composite > $STATE.xvfb.log 2>&1 &
XPID=$!
sleep 2
export DISPLAY=:$DNUM WGPU_BACKEND=vulkan
export HOME=$STATE/home XDG_RUNTIME_DIR=$STATE/xdg   # fresh viewer state: no stored blueprint overrides
mkdir -p $HOME $XDG_RUNTIME_DIR; chmod 700 $XDG_RUNTIME_DIR
"$BIN" --port auto "$RRD" > $STATE.viewer.log 2>&1 &
VPID=$!
echo "Xvfb=$XPID viewer=$VPID"
sleep "$WAIT"
import -window root "${OUT}.png"
echo "viewer alive: $(kill -0 $VPID 2>/dev/null && echo yes || echo no)"
kill $VPID 2>/dev/null; for i in 1 2 3 4 5; do kill -0 $VPID 2>/dev/null || break; sleep 1; done; kill -9 $VPID 2>/dev/null
kill $XPID 2>/dev/null; for i in 1 2 3 4 5; do kill -0 $XPID 2>/dev/null || break; sleep 1; done; kill -9 $XPID 2>/dev/null
wait 2>/dev/null
echo done
