#!/bin/sh
# The console container's entrypoint (docs/deploy.md). Before `coilpilot serve` starts, the
# robot and the tracker must be chosen explicitly: the console's own default is the digital
# twin, which a hospital deployment must never fall back to silently.
set -eu

if [ "${1:-}" = "coilpilot" ] && [ "${2:-}" = "serve" ]; then
    for name in COILPILOT_ROBOT COILPILOT_TRACKER; do
        eval "value=\${$name:-}"
        if [ -z "$value" ]; then
            echo "coilpilot container: $name is not set. Choose it explicitly in .env:" \
                 "COILPILOT_ROBOT=ur:<robot address> (or twin for a training console)," \
                 "COILPILOT_TRACKER=ndi:<address>, openigtlink:<address>:<port> (or twin)." >&2
            exit 64
        fi
    done
    if [ "$COILPILOT_ROBOT" = "twin" ] && [ -n "${COILPILOT_INSTALLATION_FILE:-}" ]; then
        echo "coilpilot container: COILPILOT_ROBOT=twin: the twin's own geometry is used," \
             "not $COILPILOT_INSTALLATION_FILE" >&2
        unset COILPILOT_INSTALLATION_FILE
    fi
fi
exec "$@"
