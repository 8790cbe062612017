# The pi2-dist image: router, worker and learner are the same image with different commands.
# Build from the repository root:  docker build -f deploy/Dockerfile -t pi2-dist:0.1.0 .
# Its steps are deploy/README.md's "1. Install on each machine" (tests/test_deploy_files.py checks).
FROM debian:12-slim

# step 1: system packages
RUN apt-get update && apt-get install -y --no-install-recommends python3 python3-venv make openssl ca-certificates && rm -rf /var/lib/apt/lists/*
# step 2: the source tree (on a machine: git clone into /opt/pi2-dist)
COPY . /opt/pi2-dist
WORKDIR /opt/pi2-dist
# step 3: the virtualenv with the package and its extras (.venv/bin/pi2)
RUN make install
# step 4: an unprivileged user that owns the run directories
RUN useradd --system --uid 10001 --home-dir /var/lib/pi2 --create-home pi2

USER pi2
WORKDIR /var/lib/pi2
ENV PATH=/opt/pi2-dist/.venv/bin:$PATH
EXPOSE 7447
ENTRYPOINT ["/opt/pi2-dist/.venv/bin/pi2"]
CMD ["--help"]
