# The compose setup over TLS + user/password + ACL (an override of docker-compose.yml). From the
# repository root:
#   deploy/make-certs.sh deploy/secrets/certs
#   PI2_CERTS_PATH=/etc/pi2/certs deploy/install-configs.sh deploy/secrets/certs deploy/secrets
#   sudo chown -R 10001 deploy/secrets             # the image runs as uid 10001; keys stay mode 600
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.secure.yml up --scale worker=4
# deploy/secrets/ is git- and docker-ignored. Clients dial tls/pi2-router:7447, a name the router
# certificate carries by default.
services:
  router:
    command: ["router", "--config", "/etc/pi2/router.json5", "--listen", "tls/0.0.0.0:7447"]
    volumes:
      - ./secrets:/etc/pi2:ro
    networks:
      default:
        aliases: [pi2-router]

  worker:
    command: ["worker", "--config", "/etc/pi2/worker.json5", "--connect", "tls/pi2-router:7447", "--threads", "1"]
    volumes:
      - ./secrets:/etc/pi2:ro

  learner:
    command: ["learner", "--config", "/etc/pi2/learner.json5", "--connect", "tls/pi2-router:7447",
              "--task", "viapoint-10", "--updates", "100", "--rollouts", "10", "--seed", "0",
              "--out", "/runs/compose-viapoint-10", "--no-progress"]
    volumes:
      - ./secrets:/etc/pi2:ro
