# The Trepang BlueOS extension: the onboard part of Trepang in one image that BlueOS's
# Extensions Manager installs and runs — the Zenoh router, the vehicle gateway (MAVLink to the
# autopilot through BlueOS's MAVLink router) and the control plane, whose console is the
# extension's web page; the detector and the fuzzy servo too when built on trepang-ml.
#
#   docker build -f deploy/blueos/Dockerfile --build-arg VERSION=0.1.0 -t trepang-blueos deploy/blueos
#   (--build-arg TREPANG_IMAGE=trepang-ml:latest --build-arg SERVICES="vehicle_gateway control_plane detector fuzzy_servo")
#
# The labels are what BlueOS reads (docs/deploy.md#blueos): `permissions` is the Docker create
# payload BlueOS applies, editable in the Extensions Manager's settings.
ARG TREPANG_IMAGE=trepang:latest
FROM ${TREPANG_IMAGE}
ARG VERSION=0.1.0
ARG SERVICES="vehicle_gateway control_plane"
ARG REPOSITORY=https://github.com/trepang/trepang
USER root
COPY start.sh /opt/trepang/blueos-start.sh
# BlueOS's MAVLink router offers a UDP server endpoint to the extension (MAVLink Endpoints page:
# a "UDP Server" on 0.0.0.0:14770, docs/deploy.md); the container reaches the host as
# host.docker.internal.
ENV TREPANG_BLUEOS_SERVICES=${SERVICES} \
    TREPANG_VEHICLE_GATEWAY_MAVLINK=udpout:host.docker.internal:14770 \
    TREPANG_CONTROL_PLANE_HOST=0.0.0.0 \
    TREPANG_CONTROL_PLANE_PORT=8000
EXPOSE 8000/tcp 7447/tcp
LABEL version="${VERSION}"
LABEL permissions='{\
  "ExposedPorts": {"8000/tcp": {}, "7447/tcp": {}},\
  "HostConfig": {\
    "Binds": ["/usr/blueos/extensions/trepang:/var/lib/trepang"],\
    "ExtraHosts": ["host.docker.internal:host-gateway"],\
    "PortBindings": {\
      "8000/tcp": [{"HostPort": ""}],\
      "7447/tcp": [{"HostPort": "7447"}]\
    },\
    "RestartPolicy": {"Name": "unless-stopped"}\
  },\
  "Env": [\
    "TREPANG_VEHICLE_GATEWAY_MAVLINK=udpout:host.docker.internal:14770",\
    "TREPANG_VEHICLE=rov1"\
  ]\
}'
LABEL authors='[{"name": "Trepang contributors", "email": ""}]'
LABEL company='{"about": "Open-source autonomy for small ROVs that find and capture sea organisms", "name": "Trepang", "email": ""}'
LABEL type="tool"
LABEL tags='["autonomy", "vision", "navigation"]'
LABEL readme="${REPOSITORY}/raw/{tag}/docs/deploy.md"
LABEL links='{"source": "'"${REPOSITORY}"'", "documentation": "'"${REPOSITORY}"'/blob/{tag}/docs/deploy.md"}'
LABEL requirements="core >= 1.1"
LABEL org.opencontainers.image.title="trepang-blueos" \
      org.opencontainers.image.description="Trepang for BlueOS: the Zenoh router, the vehicle gateway and the control plane of a BlueROV2"
ENTRYPOINT ["tini", "-g", "--", "/opt/trepang/blueos-start.sh"]
CMD []
