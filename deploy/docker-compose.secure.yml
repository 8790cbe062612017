# The compose setup over TLS + user/password + ACL, with one identity per worker. From the
# repository root:
#   deploy/make-certs.sh deploy/secrets --workers w1,w2   # configs name /etc/pi2/... (the mounts below)
#   sudo chown -R 10001 deploy/secrets                    # the image runs as uid 10001; keys stay mode 600
#   docker compose -f deploy/docker-compose.secure.yml up
# Each container mounts only its own directory of deploy/secrets/ (read-only): never ca.key, never
# another role's key or password. A worker's identity is its id, so there is one service per worker
# id instead of --scale. Another worker: `sudo deploy/make-certs.sh deploy/secrets --workers w3` (then
# chown as above), a worker-w3 service like worker-w2 below, `docker compose -f
# deploy/docker-compose.secure.yml restart router` (it reads users and rules when it starts) and
# `... up -d worker-w3`. Revoking: `--revoke w3`, remove the service, restart the router.
# deploy/secrets/ is git- and docker-ignored. Clients dial tls/pi2-router:7447, a name the router
# certificate carries by default.
name: pi2-secure

x-pi2: &pi2
  image: pi2-dist:0.1.0
  restart: unless-stopped

services:
  router:
    <<: *pi2
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    command: ["router", "--config", "/etc/pi2/router/router.json5", "--listen", "tls/0.0.0.0:7447"]
    volumes:
      - ./secrets/router:/etc/pi2/router:ro
    ports:
      - "7447:7447"        # workers on other machines may dial this host
    networks:
      default:
        aliases: [pi2-router]

  worker-w1:
    <<: *pi2
    command: ["worker", "--config", "/etc/pi2/workers/w1/worker.json5", "--connect", "tls/pi2-router:7447",
              "--id", "w1", "--threads", "1"]
    volumes:
      - ./secrets/workers/w1:/etc/pi2/workers/w1:ro
    depends_on: [router]
    deploy:
      resources:
        limits:
          cpus: "1"

  worker-w2:
    <<: *pi2
    command: ["worker", "--config", "/etc/pi2/workers/w2/worker.json5", "--connect", "tls/pi2-router:7447",
              "--id", "w2", "--threads", "1"]
    volumes:
      - ./secrets/workers/w2:/etc/pi2/workers/w2:ro
    depends_on: [router]
    deploy:
      resources:
        limits:
          cpus: "1"

  learner:
    <<: *pi2
    command: ["learner", "--config", "/etc/pi2/learner/learner.json5", "--connect", "tls/pi2-router:7447",
              "--task", "viapoint-10", "--updates", "100", "--rollouts", "10", "--seed", "0",
              "--out", "/runs/compose-viapoint-10", "--no-progress"]
    volumes:
      - ./secrets/learner:/etc/pi2/learner:ro
      - ../runs:/runs
    depends_on: [router, worker-w1, worker-w2]
    restart: "no"
