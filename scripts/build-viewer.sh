#!/usr/bin/env bash
# The report's 3-D view: three.js from the npm registry (pinned in pipeline/viewer/package-lock.json),
# bundled with our viewer.js into one file that report.html inlines (no network when the page is opened).
# Usage: scripts/build-viewer.sh OUTFILE. Without Node.js/npm it installs Debian's (as root) or says how.
set -eu
out="$(realpath -m "$1")"
cd "$(dirname "$0")/../pipeline/viewer"
if ! command -v npm >/dev/null; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nodejs npm
  else
    echo "npm not found: install it (apt-get install nodejs npm) for the report's 3-D view" >&2
    exit 1
  fi
fi
npm ci --no-audit --no-fund --loglevel=error
mkdir -p "$(dirname "$out")"
node_modules/.bin/esbuild viewer.js --bundle --minify --format=iife --log-level=warning --outfile="$out.tmp"
mv "$out.tmp" "$out"
echo "report viewer: $out ($(wc -c <"$out") bytes)"
