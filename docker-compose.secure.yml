# Access control for docker-compose.yml: the coordinator (the router) authenticates every
# container and enforces a per-run access-control policy (see docs/deployment.md, "Access control").
# Generate fresh credentials first, OUTSIDE the repository (the repository is the image's
# build context), then overlay this file:
#
#   qnash secure ~/qnash-secure --config configs/paper.toml \
#       --connect tcp/coordinator:7447 --listen tcp/0.0.0.0:7447 --router-dir /secure
#   QNASH_SECURE_DIR=~/qnash-secure \
#       docker compose -f docker-compose.yml -f docker-compose.secure.yml up --exit-code-from coordinator
#
# --config must have as many players as there are player services (5), and --run (default
# `default`) must match the services' run. Each container gets only its own file, read-only:
# the coordinator router.json5 and passwords.txt, every other service USER.json5 with its
# password. The files are mode 0600, so the containers must run as root (as here) or as
# their owner. Not run by the test suite (tests/test_secure.py checks this file's shape and
# runs the same files on one host without containers). No `version:` key, as in
# docker-compose.yml.

services:
  coordinator:
    command: qnash coordinator --listen tcp/0.0.0.0:7447 --out /runs/${QNASH_MCAP_NAME:-run}.mcap --lockstep --json --zenoh-config /secure/router.json5
    volumes:
      - ${QNASH_SECURE_DIR:?run qnash secure DIR first and set QNASH_SECURE_DIR=DIR}/router.json5:/secure/router.json5:ro
      - ${QNASH_SECURE_DIR:?run qnash secure DIR first and set QNASH_SECURE_DIR=DIR}/passwords.txt:/secure/passwords.txt:ro

  jammer:
    command: qnash jammer --connect tcp/coordinator:7447 --zenoh-config /secure/jammer.json5
    volumes:
      - ${QNASH_SECURE_DIR:?run qnash secure DIR first and set QNASH_SECURE_DIR=DIR}/jammer.json5:/secure/jammer.json5:ro

  player1:
    command: qnash player --id 1 --connect tcp/coordinator:7447 --zenoh-config /secure/player1.json5
    volumes:
      - ${QNASH_SECURE_DIR:?run qnash secure DIR first and set QNASH_SECURE_DIR=DIR}/player1.json5:/secure/player1.json5:ro
  player2:
    command: qnash player --id 2 --connect tcp/coordinator:7447 --zenoh-config /secure/player2.json5
    volumes:
      - ${QNASH_SECURE_DIR:?run qnash secure DIR first and set QNASH_SECURE_DIR=DIR}/player2.json5:/secure/player2.json5:ro
  player3:
    command: qnash player --id 3 --connect tcp/coordinator:7447 --zenoh-config /secure/player3.json5
    volumes:
      - ${QNASH_SECURE_DIR:?run qnash secure DIR first and set QNASH_SECURE_DIR=DIR}/player3.json5:/secure/player3.json5:ro
  player4:
    command: qnash player --id 4 --connect tcp/coordinator:7447 --zenoh-config /secure/player4.json5
    volumes:
      - ${QNASH_SECURE_DIR:?run qnash secure DIR first and set QNASH_SECURE_DIR=DIR}/player4.json5:/secure/player4.json5:ro
  player5:
    command: qnash player --id 5 --connect tcp/coordinator:7447 --zenoh-config /secure/player5.json5
    volumes:
      - ${QNASH_SECURE_DIR:?run qnash secure DIR first and set QNASH_SECURE_DIR=DIR}/player5.json5:/secure/player5.json5:ro
