# The networked emulation: the coordinator (a Zenoh router in a Python session), the jammer
# and five players, each in its own container running the command one would type on a
# separate host. Runs to completion: the coordinator writes runs/<name>.mcap, prints the
# summary JSON and exits; the others exit when it says stop.
#
#   docker compose up --exit-code-from coordinator   # configs/paper.toml, its own rounds
#   QNASH_CONFIG=configs/paper-nodos.toml QNASH_ROUNDS=2000 docker compose up --exit-code-from coordinator
#
# --exit-code-from coordinator: exit with the coordinator's code (plain `up` exits 0 even when
# the run failed). While it runs, `qnash monitor --connect tcp/localhost:7447` on the host
# watches it (the coordinator's router port is published on the host's loopback).
#
# Variables: QNASH_CONFIG (path inside the image, i.e. relative to the repo), QNASH_ROUNDS
# (unset = the config's rounds), QNASH_RUNS_DIR (host folder for the MCAP, default ./runs),
# QNASH_MCAP_NAME (MCAP file name without .mcap), QNASH_HOST_PORT (the host's loopback port
# for the router, default 7447), BASE_IMAGE and PIP_ARGS (build args; see Dockerfile and
# .ci/docker.sh for an offline build).
#
# Python games ([game] kind = "python", docs/games.md): every container mounts the host's
# ./games read-only at /app/games, where the image has its own copy, so every process runs
# the same module (each checks the digest the coordinator serves) and an edited game needs
# no rebuild. A config of your own goes into ./configs (mounted into the coordinator):
#   QNASH_CONFIG=configs/cournot.toml docker compose up --exit-code-from coordinator
#
# No `version:` key: it is obsolete in compose v2 (which warns about it), and docker-compose
# 1.29 (Debian 12, used by .ci/docker.sh) reads a file without it as the Compose
# Specification, `init` included.

x-qnash: &qnash
  image: localhost/qnash:latest   # localhost/: never looked up on Docker Hub
  init: true                      # a real PID 1: SIGTERM (down, Ctrl-C) stops Python at once
  networks: [qnash]
  volumes:
    - ./games:/app/games:ro       # python games' modules: the same files in every container

x-client: &client
  <<: *qnash
  # Build once (coordinator) before the clients need the image; not a readiness wait.
  depends_on: [coordinator]

services:
  coordinator:
    <<: *qnash
    build:
      context: .
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
        PIP_ARGS: ${PIP_ARGS:-}
    command: qnash coordinator --listen tcp/0.0.0.0:7447 --out /runs/${QNASH_MCAP_NAME:-run}.mcap --lockstep --json
    environment:
      - QNASH_CONFIG=${QNASH_CONFIG:-configs/paper.toml}
      - QNASH_ROUNDS   # passed only if set where compose runs
    volumes:
      - ${QNASH_RUNS_DIR:-./runs}:/runs
      - ./games:/app/games:ro
      - ./configs:/app/configs:ro
    # The router's port on the host's loopback only, for `qnash monitor --connect
    # tcp/localhost:7447`: the bus is unauthenticated here (see docker-compose.secure.yml), so
    # anyone who could reach it from the network could publish as any player.
    ports:
      - "127.0.0.1:${QNASH_HOST_PORT:-7447}:7447"

  jammer:
    <<: *client
    command: qnash jammer --connect tcp/coordinator:7447

  player1:
    <<: *client
    command: qnash player --id 1 --connect tcp/coordinator:7447
  player2:
    <<: *client
    command: qnash player --id 2 --connect tcp/coordinator:7447
  player3:
    <<: *client
    command: qnash player --id 3 --connect tcp/coordinator:7447
  player4:
    <<: *client
    command: qnash player --id 4 --connect tcp/coordinator:7447
  player5:
    <<: *client
    command: qnash player --id 5 --connect tcp/coordinator:7447

networks:
  qnash: {}
