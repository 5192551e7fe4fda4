#!/usr/bin/env bash
# Container health check without curl: GET /health over bash's /dev/tcp, healthy on HTTP 200.
# The port comes from GEOATTN_HTTP_ADDR (default 0.0.0.0:8080); the check always dials loopback.
#   geoattn-healthcheck [PATH]      (PATH defaults to /health; /ready for readiness)
set -uo pipefail
addr="${GEOATTN_HTTP_ADDR:-0.0.0.0:8080}"
port="${addr##*:}"
path="${1:-/health}"
exec 3<>"/dev/tcp/127.0.0.1/$port" || { echo "unhealthy: cannot connect to 127.0.0.1:$port" >&2; exit 1; }
printf 'GET %s HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n' "$path" >&3
status=""
IFS= read -r -t 5 status <&3 || true
exec 3>&-
case "$status" in
  "HTTP/1."?" 200"*) exit 0 ;;
  *) echo "unhealthy: $path answered '${status%$'\r'}'" >&2; exit 1 ;;
esac
