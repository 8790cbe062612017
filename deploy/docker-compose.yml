# One machine (or a Docker host) running a router, N workers and one learner, plain TCP inside the
# compose network. From the repository root:
#   docker build -f deploy/Dockerfile -t pi2-dist:0.1.0 .
#   mkdir -p runs && sudo chown 10001 runs        # the image runs as uid 10001 (user pi2)
#   docker compose -f deploy/docker-compose.yml up --scale worker=4
# The curve lands in runs/compose-viapoint-10/curve.csv.
name: pi2

services:
  router:
    image: pi2-dist:0.1.0
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "7447:7447"        # workers on other machines may dial this host
    restart: unless-stopped

  worker:
    image: pi2-dist:0.1.0
    # the worker id defaults to HOSTNAME-PID: the container id, unique per replica
    command: ["worker", "--connect", "tcp/router:7447", "--threads", "1"]
    depends_on: [router]
    restart: unless-stopped
    deploy:
      replicas: 2
      resources:
        limits:
          cpus: "1"

  learner:
    image: pi2-dist:0.1.0
    command: ["learner", "--connect", "tcp/router:7447", "--task", "viapoint-10", "--updates", "100",
              "--rollouts", "10", "--seed", "0", "--out", "/runs/compose-viapoint-10", "--no-progress"]
    volumes:
      - ../runs:/runs
    depends_on: [router, worker]
    restart: "no"
