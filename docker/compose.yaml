# paracoord on docker compose: one router, one coordinator, N agents (default 4).
#
#   docker compose -f docker/compose.yaml up --build --scale agent=8
#   docker compose -f docker/compose.yaml run --rm client             # coordinator status
#   docker compose -f docker/compose.yaml run --rm client submit /data/problem.json \
#       --connect tcp/router:7447 --deployment demo                    # solve a problem file
#
# Every container runs the same image; the commands are ordinary `paracoord` subcommands.
# TLS: see docker/tls/README.md (mount the certificates, switch the endpoints to tls/...).
name: paracoord

x-paracoord: &paracoord
  image: paracoord:latest
  restart: unless-stopped
  init: true
  stop_grace_period: 10s
  environment:
    PARACOORD_DEPLOYMENT: ${PARACOORD_DEPLOYMENT:-demo}
  volumes:
    - ./zenoh-router.json5:/etc/paracoord/zenoh-router.json5:ro
    - ./zenoh-client.json5:/etc/paracoord/zenoh-client.json5:ro
    # - ./tls:/etc/paracoord/tls:ro

services:
  router:
    <<: *paracoord
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["router", "--config", "/etc/paracoord/zenoh-router.json5",
              "--listen", "tcp/0.0.0.0:7447", "--deployment", "${PARACOORD_DEPLOYMENT:-demo}"]
    ports:
      - "7447:7447"
      # - "7448:7448"   # TLS

  coordinator:
    <<: *paracoord
    depends_on: [router]
    command: ["coordinator", "--deployment", "${PARACOORD_DEPLOYMENT:-demo}",
              "--config", "/etc/paracoord/zenoh-client.json5",
              "--connect", "tcp/router:7447", "--log-level", "INFO"]

  agent:
    <<: *paracoord
    depends_on: [router]
    deploy:
      replicas: ${PARACOORD_AGENTS:-4}
    # One agent id per replica: the container's host name.
    command: ["agent", "--deployment", "${PARACOORD_DEPLOYMENT:-demo}",
              "--id", "agent-{hostname}",
              "--config", "/etc/paracoord/zenoh-client.json5",
              "--connect", "tcp/router:7447", "--log-level", "INFO"]

  client:
    <<: *paracoord
    restart: "no"
    profiles: ["client"]
    depends_on: [coordinator]
    volumes:
      - ./zenoh-client.json5:/etc/paracoord/zenoh-client.json5:ro
      - ${PARACOORD_DATA:-../out}:/data   # problem files for `client submit /data/...`
    command: ["submit", "--status", "--deployment", "${PARACOORD_DEPLOYMENT:-demo}",
              "--config", "/etc/paracoord/zenoh-client.json5",
              "--connect", "tcp/router:7447"]
