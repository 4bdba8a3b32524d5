# The detector alone, on another host (a GPU server, a topside PC), joined to the vehicle's
# Zenoh router: its replicas take their share of the camera stream like local ones.
#
#   TREPANG_VEHICLE_ROUTER=tcp/192.168.2.2:7447 docker compose -f compose.detector.yaml up --scale detector=2
#   (and -f compose.gpu.yaml for the GPU; docs/deploy.md#the-detector-on-a-gpu-host)
#
# The vehicle's router must listen where this host reaches it (TREPANG_ROUTER_BIND=0.0.0.0 on
# the vehicle, or its BlueOS extension, which listens on 7447). That router is locked down
# (docs/bus.md): copy the vehicle's secrets/bus_detector (made by `make secrets` there) into
# ./secrets on this host (or $TREPANG_SECRETS_DIR), mode 0600, owned by uid 1000.
name: trepang-detector

services:
  detector:
    image: ${TREPANG_ML_IMAGE:-trepang-ml:latest}
    command: ["run", "detector"]
    env_file: ${TREPANG_ENV_FILE:-deploy/trepang.env}
    restart: unless-stopped
    environment:
      TREPANG_BUS__MODE: client
      TREPANG_BUS__CONNECT: '["${TREPANG_VEHICLE_ROUTER:?set TREPANG_VEHICLE_ROUTER to the vehicle router endpoint, e.g. tcp/192.168.2.2:7447}"]'
      TREPANG_BUS__CONNECT_TIMEOUT_S: "30"
      TREPANG_DETECTOR_THREADS: ${TREPANG_DETECTOR_THREADS:-0}
      # the vehicle's router is locked down: the detector logs in as itself
      TREPANG_BUS__USER: detector
      TREPANG_BUS__PASSWORD_FILE: /run/secrets/bus_detector
    secrets: [bus_detector]
    healthcheck:
      test: ["CMD", "python3", "-m", "shared.health", "--timeout", "25"]
      interval: 10s
      timeout: 30s
      retries: 3
      start_period: 60s
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]

secrets:
  bus_detector:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/bus_detector
