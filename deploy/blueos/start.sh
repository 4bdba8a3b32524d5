#!/bin/sh
# The Trepang BlueOS extension's entry point (under tini, as root): BlueOS binds its extension
# folder, owned by root, at /var/lib/trepang; it is handed to the trepang user, and the onboard
# services run as that user, supervised by `trepang up`: a Zenoh router listening on every
# interface (the topside router and GPU hosts join at 7447) and $TREPANG_BLUEOS_SERVICES.
set -eu
mkdir -p /var/lib/trepang/recordings
chown trepang:trepang /var/lib/trepang /var/lib/trepang/recordings
echo "trepang-blueos: ${TREPANG_BLUEOS_SERVICES}; vehicle at ${TREPANG_VEHICLE_GATEWAY_MAVLINK}; bus on tcp/0.0.0.0:7447"
# shellcheck disable=SC2086  # the services are a list of words
exec setpriv --reuid=trepang --regid=trepang --init-groups -- \
    trepang up --router-listen tcp/0.0.0.0:7447 --only ${TREPANG_BLUEOS_SERVICES} --status-interval 60
