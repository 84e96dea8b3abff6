# fleetd on the fleet PC, as a container. No Docker engine runs in CI: keep this simple.
#   docker build -t fleetd .
#   docker run --rm --network host -v /etc/fleetd:/etc/fleetd:ro fleetd            # the daemon
#   docker run --rm --network host -v /etc/fleetd:/etc/fleetd:ro fleetd router --config /etc/fleetd/fleet.yaml
#   docker run --rm --network host --device /dev/ttyUSB0 --group-add dialout \
#       -v /etc/fleetd:/etc/fleetd:ro --entrypoint fleet-driver fleetd --config /etc/fleetd/fleet.yaml --robot r1
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OPENBLAS_NUM_THREADS=1 \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    NUMBA_CACHE_DIR=/var/cache/fleetd/numba

WORKDIR /opt/fleetd/src
# Direct dependencies are pinned (==) in pyproject.toml, every transitive one by constraints.txt;
# the hardware extras bring the CANopen layer (can), pyserial (serial) and rosbags (ros2: ROS 2
# robots over Zenoh) for the drivers, and the view extra the Foxglove server and MCAP records.
COPY pyproject.toml README.md constraints.txt ./
COPY fleetd/ fleetd/
COPY drivers/ drivers/
RUN pip install --constraint constraints.txt ".[can,serial,ros2,view]" \
    && useradd --system --uid 10001 --user-group --home-dir /var/lib/fleetd --create-home fleetd \
    && mkdir -p /etc/fleetd \
    && install -d -o fleetd -g fleetd /var/cache/fleetd /var/cache/fleetd/numba

# The demo fleet as the default config; mount your own over /etc/fleetd.
COPY config/ /usr/share/fleetd/config/
COPY config/square4.yaml /etc/fleetd/fleet.yaml

USER fleetd
WORKDIR /var/lib/fleetd
# The compiled S2 tick (fleetd/control/compiled.py) and the map's kernels
# (fleetd/gridmap_kernels.py, fleetd/control/gridplan.py) compiled once into numba's cache, as
# the user that runs the daemon; a host whose CPU differs from the build host's compiles them
# again at the daemon's first start (some seconds, before the control loop starts).
RUN python -c "import fleetd.control.compiled, fleetd.gridmap_kernels, fleetd.control.gridplan"
# The router's default endpoint (fleetd router); the daemon and drivers connect to it.
EXPOSE 7447
ENTRYPOINT ["fleetd"]
CMD ["run", "--config", "/etc/fleetd/fleet.yaml"]
