# Trepang in containers: the Zenoh router and one container per service, every service a
# Zenoh client of the router by its service name (tcp/router:7447). docs/deploy.md has the
# recipes; in short:
#
#   make images secrets                    # build trepang + trepang-ml; make secrets/control_plane_token
#   docker compose --profile sim up        # the stack on the simulated ROV (the containerised `make demo`)
#   docker compose up --scale detector=3   # three detectors share the camera stream
#   docker compose -f compose.yaml -f compose.gpu.yaml up     # the detector on an NVIDIA GPU
#
# Settings: TREPANG_* variables from the env file (deploy/trepang.env, or the one
# TREPANG_ENV_FILE names); the variables below (${...}) from the shell or ./.env. The control
# plane's token is a compose secret (a file, never this file nor the environment).

name: trepang

x-service: &service
  image: ${TREPANG_IMAGE:-trepang:latest}
  env_file: ${TREPANG_ENV_FILE:-deploy/trepang.env}
  restart: unless-stopped
  depends_on:
    router:
      condition: service_started
  # The images' HEALTHCHECK, spelt out: the liveliness token of the service in the container,
  # asked over the bus (`trepang health`, docs/deploy.md#health).
  healthcheck:
    test: ["CMD", "python3", "-m", "shared.health", "--timeout", "25"]
    interval: 10s
    timeout: 30s
    retries: 3
    start_period: 60s
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  logging:
    driver: json-file
    options: {max-size: 10m, max-file: "3"}

x-bus: &bus
  # Every service is a client of the router by its service name; a container that starts
  # before the router listens waits for it (up to 30 s) instead of failing.
  TREPANG_BUS__MODE: client
  TREPANG_BUS__CONNECT: '["tcp/router:7447"]'
  TREPANG_BUS__CONNECT_TIMEOUT_S: "30"
  # ACCESS CONTROL (placeholder, added with the router's ACL): each service's bus user and
  # its password as a compose secret, e.g. for the fuzzy servo:
  #   TREPANG_BUS__USER: fuzzy_servo
  #   TREPANG_BUS__PASSWORD_FILE: /run/secrets/bus_fuzzy_servo

services:
  router:
    <<: *service
    depends_on: {}
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    # ACCESS CONTROL (placeholder): the ACL generated from the ServiceSpecs and the users'
    # passwords from a compose secret:
    #   command: ["router", "--listen", "tcp/0.0.0.0:7447", "--acl", "auto", "--users", "/run/secrets/bus_users"]
    #   secrets: [bus_users]
    ports:
      # tools on this host (trepang record, a second router) reach the bus here
      - "${TREPANG_ROUTER_BIND:-127.0.0.1}:${TREPANG_ROUTER_PORT:-7447}:7447"

  simulator:
    <<: *service
    profiles: [sim]
    command: ["run", "simulator"]
    environment:
      <<: *bus
      TREPANG_SIMULATOR_MAVLINK: '["tcp:0.0.0.0:5760"]'
      # the world waits for the detector's answers (as `trepang up` runs it; README "Clocks")
      TREPANG_SIMULATOR_LOCKSTEP: "true"

  vehicle_gateway:
    <<: *service
    command: ["run", "vehicle_gateway"]
    environment:
      <<: *bus
      # the simulator by default; a ROV through BlueOS: TREPANG_MAVLINK=udpin:0.0.0.0:14550
      TREPANG_VEHICLE_GATEWAY_MAVLINK: ${TREPANG_MAVLINK:-tcp:simulator:5760}

  control_plane:
    <<: *service
    command: ["run", "control_plane"]
    environment:
      <<: *bus
      TREPANG_CONTROL_PLANE_HOST: 0.0.0.0
      TREPANG_CONTROL_PLANE_TOKEN_FILE: /run/secrets/control_plane_token
    secrets: [control_plane_token]
    ports:
      # loopback only by default: the API arms the vehicle (TREPANG_API_BIND=0.0.0.0 behind a firewall)
      - "${TREPANG_API_BIND:-127.0.0.1}:${TREPANG_API_PORT:-8000}:8000"

  fuzzy_servo:
    <<: *service
    command: ["run", "fuzzy_servo"]
    environment:
      <<: *bus

  recorder:
    <<: *service
    command: ["run", "recorder"]
    environment:
      <<: *bus
    volumes:
      - recordings:/var/lib/trepang/recordings

  detector:
    # scaled apart: `--scale detector=N` replicas share the camera stream (liveliness ranks)
    <<: *service
    image: ${TREPANG_ML_IMAGE:-trepang-ml:latest}
    command: ["run", "detector"]
    environment:
      <<: *bus
      TREPANG_DETECTOR_THREADS: ${TREPANG_DETECTOR_THREADS:-1}

secrets:
  control_plane_token:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/control_plane_token

volumes:
  recordings:
