#!/usr/bin/env bash
# Render a recording in the Rerun web viewer (headless Chromium, software rendering) and save a PNG.
#   docs/screenshot/make_screenshot.sh RECORDING.rrd [OUT.png] [WAIT_SECONDS]
# Needs: Debian's chromium (apt-get install chromium), node + npm (installs playwright-core here), the project venv.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
rrd="$(realpath "$1")"
out="$(realpath -m "${2:-$here/../evaluate.png}")"
wait_s="${3:-45}"
rerun_bin="${RERUN:-$here/../../.venv/bin/rerun}"
export XDG_CONFIG_HOME="${TMPDIR:-/tmp}/cdpr_ti_rerun_config" XDG_DATA_HOME="${TMPDIR:-/tmp}/cdpr_ti_rerun_data"
[ -d "$here/node_modules/playwright-core" ] || (cd "$here" && npm install --silent --no-audit --no-fund)
if (exec 3<>/dev/tcp/127.0.0.1/9090) 2>/dev/null; then echo "port 9090 is in use (another viewer?)" >&2; exit 1; fi
# The venv's rerun is a wrapper that starts the viewer binary as a child: run both in their own process group.
setsid "$rerun_bin" --serve-web --web-viewer-port 9090 --port 9876 "$rrd" > "${TMPDIR:-/tmp}/cdpr_ti_rerun_serve.log" 2>&1 &
server=$!
trap 'kill -- -$server 2>/dev/null || true' EXIT
for _ in $(seq 60); do (exec 3<>/dev/tcp/127.0.0.1/9090) 2>/dev/null && break; sleep 0.5; done
(cd "$here" && node shoot.mjs "$out" "$wait_s")
