#!/usr/bin/env bash
# The last step of `make demo`: a phone on the LAN. Issues a device token once, waits for the
# gateway, then sends the demo session's phone queries through the HTTP API with
# `evsbox query` (with the phone's prior) and prints each answer beside the ground truth.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release}
DEMO=.evsbox/demo
SESSION=$DEMO/office/sessions/week1/phone
URL=http://127.0.0.1:8870
if [ ! -s "$DEMO/token" ]; then
  "$BIN/evsbox" --config config/demo.toml token issue demo-phone > "$DEMO/token"
fi
TOKEN=$(cat "$DEMO/token")
for _ in $(seq 1 50); do
  if (exec 3<>/dev/tcp/127.0.0.1/8870) 2>/dev/null; then break; fi
  sleep 0.2
done
CAMERA=$(python3 -c 'import json,sys; c=json.load(open(sys.argv[1])); print("%s:%d,%d,%s" % (c["model"], c["width"], c["height"], ",".join(str(p) for p in c["params"])))' "$SESSION/camera.json")
echo "phone queries through $URL/v1/localize (ground truth from $SESSION/queries.csv):"
RESULTS=$(mktemp)
trap 'rm -f "$RESULTS"' EXIT
# Each query carries the phone's own drifting pose estimate (the session's VIO-like prior, as
# an AR app would send it) with σ 0.3 m and 3°: the optimizer refuses answers it rules out.
tail -n +2 "$SESSION/queries.csv" | head -n "${QUERIES:-8}" | while IFS=, read -r -a f; do
  name=${f[0]} ts=${f[1]} tx=${f[6]} ty=${f[7]} tz=${f[8]}
  prior=()
  if [ -n "${f[16]:-}" ]; then
    prior=(--prior "${f[20]},${f[21]},${f[22]},${f[16]},${f[17]},${f[18]},${f[19]},0.3,3")
  fi
  answer=$("$BIN/evsbox" query --url "$URL" --token "$TOKEN" --image "$SESSION/$name" --camera "$CAMERA" --timestamp "$ts" ${prior[@]+"${prior[@]}"} 2>/dev/null || true)
  python3 - "$name" "$tx" "$ty" "$tz" "$answer" "$RESULTS" <<'PY'
import json, math, sys, textwrap
name, tx, ty, tz, text, results = sys.argv[1], *map(float, sys.argv[2:5]), sys.argv[5], sys.argv[6]
error = None
try:
    a = json.loads(text)
except ValueError:
    print(f"  {name}: no answer ({textwrap.shorten(text, width=80, placeholder=' …')!r})")
else:
    if "pose" in a:
        x, y, z = a["pose"]["position"]
        error = math.dist((x, y, z), (tx, ty, tz))
        print(f"  {name}: at ({x:6.2f}, {y:6.2f}, {z:5.2f}) m ± {a['accuracy']['position_m']:.3f}, {a['inliers']['static']} static inliers, error {error:.3f} m")
    else:
        e = a.get("error", {})
        # Shortened at a word, never mid-word (the full reason is in the optimizer's log).
        message = textwrap.shorten(e.get("message", text), width=160, placeholder=" …")
        print(f"  {name}: {e.get('code', '?')}: {message}")
with open(results, "a") as out:
    out.write(json.dumps({"query": name, "error_m": error}) + "\n")
PY
done
# The verdict: the daemons' health as monitoring sees it, and what the phone got.
HEALTH=$("$BIN/evsbox" --config config/demo.toml status --health 2>/dev/null || true)
python3 - "$RESULTS" "$HEALTH" "${LOG:-/tmp/evsbox-evsbox/run.log}" <<'PY'
import json, statistics, sys
results, health_text, log = sys.argv[1], sys.argv[2], sys.argv[3]
answers = [json.loads(line) for line in open(results)]
errors = sorted(a["error_m"] for a in answers if a["error_m"] is not None)
try:
    health = json.loads(health_text)
except ValueError:
    health = {"healthy": False, "alive": 0, "expected": 7, "degraded": {}, "dead": {}}
if health["healthy"]:
    daemons = f"{health['alive']} of {health['expected']} daemons healthy"
else:
    trouble = sorted(set(health.get("degraded", {})) | set(health.get("dead", {})))
    daemons = f"NOT HEALTHY ({health['alive']} of {health['expected']} alive; see {', '.join(trouble) or 'evsbox status'})"
if errors:
    phones = f"{len(errors)} of {len(answers)} queries localized, median error {1000 * statistics.median(errors):.0f} mm (worst {1000 * errors[-1]:.0f} mm)"
else:
    phones = f"0 of {len(answers)} queries localized"
print()
print(f"demo: {daemons}; {phones}. Logs: {log}; more: evsbox status (--health, --json); make stop stops it.")
PY
