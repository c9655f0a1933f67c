#!/bin/sh
# Healthy while the role's loop has touched $CMARL_HEALTH_FILE within the last 10 seconds.
f="${CMARL_HEALTH_FILE:-/tmp/cmarl-health}"
[ -f "$f" ] || exit 1
age=$(( $(date +%s) - $(stat -c %Y "$f") ))
[ "$age" -lt 10 ]
