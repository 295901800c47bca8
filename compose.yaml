# One run on one host: a Zenoh router, a learner, N actors and a live dashboard.
#
#   docker compose up --build                  # 2 actors (deploy.replicas below)
#   docker compose up --scale actor=16         # 16 actors
#   docker compose down                        # stop; the checkpoints stay on the volume
#
# The run: BPP_CONFIG names a file under ./configs (mounted read-only at /app/configs),
# BPP_RUN_ID its run directory on the `runs` volume (/runs/<run id>). Both are read from
# the shell or from .env here, e.g. `BPP_CONFIG=configs/pickcube_sac_bpp.yaml docker compose
# up`. BPP_CONFIGS mounts another directory of configs instead of ./configs. Any config field
# is also a BPP_<SECTION>__<FIELD> variable inside the containers (`environment:` below).
#
# Every service is the same image (deploy/Dockerfile, ENTRYPOINT ["bpp"]); `command` is
# the bpp subcommand. Every process is a Zenoh client of the router (BPP_TRANSPORT__CONNECT).
#
# Zenoh's shared-memory transport stays off (BPP_TRANSPORT__SHARED_MEMORY): it needs the
# containers to share one IPC namespace and /dev/shm (ipc: shareable on one service,
# ipc: "service:<it>" on the others), which joins them into one failure and trust domain,
# cannot cross hosts (deploy/k8s), and buys nothing for the sizes this service sends:
# transition batches of a few KiB and one weights frame per update. TCP over the compose
# network carries them.

name: bpp

x-bpp: &bpp
  image: ${BPP_IMAGE:-bpp:latest}
  build:
    context: .
    dockerfile: deploy/Dockerfile
  working_dir: /app
  volumes:
    - ${BPP_CONFIGS:-./configs}:/app/configs:ro
  environment: &environment
    BPP_CONFIG: ${BPP_CONFIG:-configs/wahba_sac_bpp.yaml}
    BPP_RUN_ID: ${BPP_RUN_ID:-wahba-sac-bpp}
    BPP_OUTPUT_DIR: /runs
    BPP_PROGRESS: "false"
    BPP_TRANSPORT__MODE: client
    BPP_TRANSPORT__CONNECT: '["tcp/router:7447"]'
    BPP_TRANSPORT__MULTICAST_SCOUTING: "false"
    BPP_TRANSPORT__SHARED_MEMORY: "false"

services:
  router:
    <<: *bpp
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    restart: on-failure
    healthcheck:
      test: ["CMD", "bpp", "health", "--role", "router", "--timeout", "5"]
      interval: 30s
      timeout: 30s
      retries: 3
      start_period: 60s
      start_interval: 2s

  learner:
    <<: *bpp
    # Resumes from the newest checkpoint on the volume when there is one (a restart, a
    # second `docker compose up`), else starts the run.
    command: ["learner", "--resume-if-exists"]
    volumes:
      - ${BPP_CONFIGS:-./configs}:/app/configs:ro
      - runs:/runs
    restart: on-failure
    # SIGTERM (docker compose stop/down) makes the learner checkpoint, then exit 0.
    stop_grace_period: 60s
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      # Its liveliness token and a metrics frame from its main loop within 20 s.
      test: ["CMD", "bpp", "health", "--role", "learner", "--timeout", "20"]
      interval: 30s
      timeout: 60s
      retries: 3
      start_period: 120s
      start_interval: 5s

  actor:
    <<: *bpp
    # Each replica's index comes from its hostname, which Docker sets to the container id
    # (12 hex digits, read as a base-36 number): distinct containers, distinct indices, so
    # `--scale actor=N` needs no editing. Its transitions go out as bpp/<run>/transitions/actor<index>.
    command: ["actor", "--index", "hostname"]
    deploy:
      replicas: 2
    restart: on-failure
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "bpp", "health", "--role", "actor", "--index", "hostname"]
      interval: 30s
      timeout: 30s
      retries: 3
      start_period: 60s
      start_interval: 2s

  dashboard:
    <<: *bpp
    # The live viewer: open http://localhost:9090/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A9876%2Fproxy
    # (the web viewer on 9090 reads the gRPC server on 9876); the same data is recorded on
    # the runs volume, for `rerun dashboard-live.rrd` later.
    command:
      - dashboard
      - --run
      - ${BPP_RUN_ID:-wahba-sac-bpp}
      - --serve
      - --grpc-port
      - "9876"
      - --web-port
      - "9090"
      - --save
      - /runs/${BPP_RUN_ID:-wahba-sac-bpp}/dashboard-live.rrd
    ports:
      - "9090:9090"
      - "9876:9876"
    volumes:
      - ${BPP_CONFIGS:-./configs}:/app/configs:ro
      - runs:/runs
    restart: on-failure
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "bpp", "health", "--role", "dashboard", "--timeout", "5"]
      interval: 30s
      timeout: 30s
      retries: 3
      start_period: 60s
      start_interval: 2s

volumes:
  # The run directories: config.yaml, metrics.jsonl, checkpoints/, dashboard-live.rrd.
  runs:
