# Trepang in containers: the Zenoh router and one container per service, every service a
# Zenoh client of the router by its service name (tcp/router:7447). docs/deploy.md has the
# recipes; in short:
#
#   make images secrets                    # build trepang + trepang-ml; make the secrets in ./secrets
#   docker compose --profile sim up        # the stack on the simulated ROV (the containerised `make demo`)
#   docker compose up --scale detector=3   # three detectors share the camera stream
#   docker compose -f compose.yaml -f compose.gpu.yaml up     # the detector on an NVIDIA GPU
#
# Settings: TREPANG_* variables from the env file (deploy/trepang.env, or the one
# TREPANG_ENV_FILE names); the variables below (${...}) from the shell or ./.env. The control
# plane's token and the bus passwords are compose secrets (files, never this file nor the
# environment).
#
# The bus is locked down (docs/bus.md): the router generates its access control from the
# services' declarations (--acl auto) and checks each session's user and password against
# the users file; each service logs in as itself (user = service name) with its own password,
# the one secret it is given.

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
  # each service adds its bus user and password file (its compose secret bus_<service>)

services:
  router:
    <<: *service
    depends_on: {}
    # the access control generated from the ServiceSpecs; the users' passwords from a secret
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--acl", "auto", "--users", "/run/secrets/bus_users"]
    environment:
      # its health check logs in as `health`, a user with no rights: it proves the router answers
      TREPANG_BUS__USER: health
      TREPANG_BUS__PASSWORD_FILE: /run/secrets/bus_health
    secrets: [bus_users, bus_health]
    ports:
      # tools on this host (trepang record, a second router) reach the bus here
      - "${TREPANG_ROUTER_BIND:-127.0.0.1}:${TREPANG_ROUTER_PORT:-7447}:7447"

  simulator:
    <<: *service
    profiles: [sim]
    command: ["run", "simulator"]
    environment:
      <<: *bus
      TREPANG_BUS__USER: simulator
      TREPANG_BUS__PASSWORD_FILE: /run/secrets/bus_simulator
      TREPANG_SIMULATOR_MAVLINK: '["tcp:0.0.0.0:5760"]'
      # the world waits for the detector's answers (as `trepang up` runs it; README "Clocks")
      TREPANG_SIMULATOR_LOCKSTEP: "true"
    secrets: [bus_simulator]

  gaze_tracker:
    # the simulated operator's eyes on the simulator's picture; a real tracker (LSL, Tobii,
    # Pupil Labs) runs topside beside the pilot's screen: docs/gaze_tracker.md
    <<: *service
    profiles: [sim]
    command: ["run", "gaze_tracker"]
    environment:
      <<: *bus
      TREPANG_BUS__USER: gaze_tracker
      TREPANG_BUS__PASSWORD_FILE: /run/secrets/bus_gaze_tracker
      TREPANG_GAZE_TRACKER_SOURCE: sim
    secrets: [bus_gaze_tracker]

  gaze_tasking:
    # paper 001's gaze tasking beside the gaze tracker (docs/gaze_tasking.md): a fixation on an
    # organism selects it for the capture (PUT /api/v1/mode ... "target": "gaze"), a fixation on
    # the seabed makes a waypoint (POST /api/v1/goto {"source": "gaze"}). Lean image: the
    # detector answers its crops. Beside the compose gaze tracker (the simulated operator); with a
    # real tracker topside, run it there too (`trepang run gaze_tasking`).
    <<: *service
    profiles: [sim]
    command: ["run", "gaze_tasking"]
    environment:
      <<: *bus
      TREPANG_BUS__USER: gaze_tasking
      TREPANG_BUS__PASSWORD_FILE: /run/secrets/bus_gaze_tasking
    secrets: [bus_gaze_tasking]

  vehicle_gateway:
    <<: *service
    command: ["run", "vehicle_gateway"]
    environment:
      <<: *bus
      TREPANG_BUS__USER: vehicle_gateway
      TREPANG_BUS__PASSWORD_FILE: /run/secrets/bus_vehicle_gateway
      # the simulator by default; a ROV through BlueOS: TREPANG_MAVLINK=udpin:0.0.0.0:14550
      TREPANG_VEHICLE_GATEWAY_MAVLINK: ${TREPANG_MAVLINK:-tcp:simulator:5760}
    secrets: [bus_vehicle_gateway]

  control_plane:
    <<: *service
    command: ["run", "control_plane"]
    environment:
      <<: *bus
      TREPANG_BUS__USER: control_plane
      TREPANG_BUS__PASSWORD_FILE: /run/secrets/bus_control_plane
      TREPANG_CONTROL_PLANE_HOST: 0.0.0.0
      TREPANG_CONTROL_PLANE_TOKEN_FILE: /run/secrets/control_plane_token
    secrets: [control_plane_token, bus_control_plane]
    ports:
      # loopback only by default: the API arms the vehicle (TREPANG_API_BIND=0.0.0.0 behind a firewall)
      - "${TREPANG_API_BIND:-127.0.0.1}:${TREPANG_API_PORT:-8000}:8000"

  fuzzy_servo:
    <<: *service
    command: ["run", "fuzzy_servo"]
    environment:
      <<: *bus
      TREPANG_BUS__USER: fuzzy_servo
      TREPANG_BUS__PASSWORD_FILE: /run/secrets/bus_fuzzy_servo
    secrets: [bus_fuzzy_servo]

  recorder:
    <<: *service
    command: ["run", "recorder"]
    environment:
      <<: *bus
      TREPANG_BUS__USER: recorder
      TREPANG_BUS__PASSWORD_FILE: /run/secrets/bus_recorder
    secrets: [bus_recorder]
    volumes:
      - recordings:/var/lib/trepang/recordings

  detector:
    # scaled apart: `--scale detector=N` replicas share the camera stream (liveliness ranks)
    <<: *service
    image: ${TREPANG_ML_IMAGE:-trepang-ml:latest}
    command: ["run", "detector"]
    environment:
      <<: *bus
      TREPANG_BUS__USER: detector
      TREPANG_BUS__PASSWORD_FILE: /run/secrets/bus_detector
      TREPANG_DETECTOR_THREADS: ${TREPANG_DETECTOR_THREADS:-1}
    secrets: [bus_detector]

  gaze_encoder:
    # paper 000's gaze model (docs/gaze_encoder.md), started on asking (`docker compose
    # --profile gaze up`: a ResNet18 takes a core). It runs the model shipped in the image; to
    # run one of yours, put it in ${TREPANG_MODELS_DIR:-./models} (mounted read-only) and set
    # TREPANG_GAZE_ENCODER_MODEL=/var/lib/trepang/models/<file>.pt in the env file (a new file
    # at that path is picked up live).
    <<: *service
    image: ${TREPANG_ML_IMAGE:-trepang-ml:latest}
    profiles: [gaze]
    command: ["run", "gaze_encoder"]
    environment:
      <<: *bus
      TREPANG_BUS__USER: gaze_encoder
      TREPANG_BUS__PASSWORD_FILE: /run/secrets/bus_gaze_encoder
      TREPANG_GAZE_ENCODER_THREADS: ${TREPANG_GAZE_ENCODER_THREADS:-1}
    volumes:
      - ${TREPANG_MODELS_DIR:-./models}:/var/lib/trepang/models:ro
    secrets: [bus_gaze_encoder]

  policy:
    # paper 000's learned capture policy (docs/policy.md), beside the gaze encoder whose features it
    # reads (profile gaze). It runs the policy shipped in the image, learned on the shipped
    # encoder's features; to run one of yours, put a checkpoint from `trepang policy train` in
    # ${TREPANG_MODELS_DIR:-./models} (mounted read-only) and set
    # TREPANG_POLICY_MODEL=/var/lib/trepang/models/<file>.pt in the env file. While the file named
    # is missing the service runs degraded (neutral commands) and the control plane refuses
    # autonomous with the policy controller; a file that appears later is picked up live.
    <<: *service
    image: ${TREPANG_ML_IMAGE:-trepang-ml:latest}
    profiles: [gaze]
    command: ["run", "policy"]
    environment:
      <<: *bus
      TREPANG_BUS__USER: policy
      TREPANG_BUS__PASSWORD_FILE: /run/secrets/bus_policy
      TREPANG_POLICY_THREADS: ${TREPANG_POLICY_THREADS:-1}
    volumes:
      - ${TREPANG_MODELS_DIR:-./models}:/var/lib/trepang/models:ro
    secrets: [bus_policy]

# `make secrets` makes them (deploy/make-secrets.sh): the token, one password per service
# and the router's users file (user:password lines), 0600 and owned by the containers' uid
secrets:
  control_plane_token:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/control_plane_token
  bus_users:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/users.txt
  bus_health:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/bus_health
  bus_simulator:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/bus_simulator
  bus_vehicle_gateway:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/bus_vehicle_gateway
  bus_control_plane:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/bus_control_plane
  bus_fuzzy_servo:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/bus_fuzzy_servo
  bus_recorder:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/bus_recorder
  bus_detector:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/bus_detector
  bus_gaze_tracker:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/bus_gaze_tracker
  bus_gaze_encoder:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/bus_gaze_encoder
  bus_gaze_tasking:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/bus_gaze_tasking
  bus_policy:
    file: ${TREPANG_SECRETS_DIR:-./secrets}/bus_policy

volumes:
  recordings:
