# syntax=docker/dockerfile:1
# paracoord: one image for the router, the coordinator, the agents and the client.
# Build from the repository root:  docker build -f docker/Dockerfile -t paracoord:latest .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Install the package exactly as the README does: `pip install .` from a checkout.
WORKDIR /src
COPY . /src
RUN pip install . && rm -rf /src/build

# The compiled kinks of the local agents (numba), built once here: a fresh container's first
# agent would otherwise compile them inside its first answers. numba loads a cache only from
# a directory it may write, hence the permissions.
ENV NUMBA_CACHE_DIR=/var/cache/paracoord/numba
RUN mkdir -p "$NUMBA_CACHE_DIR" \
    && python -c "from agents.qp import kink_kernels; kink_kernels.warm_up()" \
    && chmod -R a+rwX /var/cache/paracoord

# Zenoh configurations (TLS endpoints templated inside, see docker/tls/README.md).
COPY docker/zenoh-router.json5 docker/zenoh-client.json5 /etc/paracoord/

RUN useradd --create-home --uid 10001 paracoord
USER paracoord
WORKDIR /home/paracoord

# Zenoh router port (tcp), and the TLS port used when TLS is enabled.
EXPOSE 7447 7448

ENTRYPOINT ["paracoord"]
CMD ["--help"]
