#!/usr/bin/env bash
# Set up, start `sanex serve` (embedded workers, DuckDB file under ./data), run the demo
# experiment to completion, print where to look (the dashboard, the experiment's report), and
# keep serving until Ctrl-C.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
PORT="${SANEX_PORT:-8000}"
URL="http://127.0.0.1:${PORT}"
.venv/bin/sanex serve --port "$PORT" --data-dir "${SANEX_DATA_DIR:-data}" &
SERVER=$!
trap 'kill $SERVER 2>/dev/null || true; wait $SERVER 2>/dev/null || true' EXIT INT TERM
for _ in $(seq 1 120); do
  if .venv/bin/python -c "import httpx,sys; sys.exit(httpx.get('$URL/health').status_code != 200)" 2>/dev/null; then break; fi
  sleep 0.5
done
# `sanex submit` prints "experiment ID (submitted): N runs" first, its progress bars go to stderr.
EXPERIMENT=$(.venv/bin/sanex submit --preset demo --url "$URL" | tee /dev/stderr | sed -n '1s/^experiment \([^ ]*\) .*/\1/p')
echo "The service keeps running at $URL until Ctrl-C:"
echo "  dashboard: $URL/"
echo "  report:    $URL/experiments/$EXPERIMENT/report?format=html"
wait $SERVER
