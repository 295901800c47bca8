# TLS, user/password authentication and access control for compose.yaml's run:
#
#   docker compose -f compose.yaml -f compose.secure.yaml up --build
#
# The one-shot service `secrets` makes, on the first `up` only, the run's Zenoh security
# files (services/secure.py) in the volume `zenoh-secrets`, mounted at /secrets: a CA
# (ca.pem; its key is not kept), the router's TLS certificate for the name `router`
# (router.pem, router.key), a password per role (<role>.password) and the router's
# dictionary of them (users.txt), the router's Zenoh config with the access-control list
# (router.json5) and each role's client config (<role>.json5). Every file is mode 0600,
# owned by the image's user. `docker compose down -v` deletes them with the run's volumes;
# new ones are made on the next `up`.
#
# The router then listens on TLS only and admits the roles learner, actor and dashboard by
# password; its ACL (default deny) lets actors put transitions, episodes and their metrics,
# the learner put weights, and the dashboard only subscribe. Each service runs with its own
# role's files. The healthchecks log in as the dashboard, the role that may only subscribe:
# the learner's check must receive the learner's metrics, which the learner's own role
# may only send.

services:
  secrets:
    image: ${BPP_IMAGE:-bpp:latest}
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        test -f /secrets/users.txt
        || exec python -m services.secure /secrets --host router --run-id "$$BPP_RUN_ID"
    environment:
      BPP_RUN_ID: ${BPP_RUN_ID:-wahba-sac-bpp}
    volumes:
      - zenoh-secrets:/secrets
    restart: "no"

  router:
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--zenoh-config", "/secrets/router.json5"]
    environment:
      BPP_TRANSPORT__CONNECT: '["tls/router:7447"]'
    volumes:
      - zenoh-secrets:/secrets:ro
    depends_on:
      secrets:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "bpp", "health", "--role", "router", "--timeout", "5",
             "--set", "transport.zenoh_config=/secrets/dashboard.json5",
             "--set", "transport.password_file=/secrets/dashboard.password"]

  learner:
    environment:
      BPP_TRANSPORT__CONNECT: '["tls/router:7447"]'
      BPP_TRANSPORT__ZENOH_CONFIG: /secrets/learner.json5
      BPP_TRANSPORT__PASSWORD_FILE: /secrets/learner.password
    volumes:
      - zenoh-secrets:/secrets:ro
    healthcheck:
      test: ["CMD", "bpp", "health", "--role", "learner", "--timeout", "20",
             "--set", "transport.zenoh_config=/secrets/dashboard.json5",
             "--set", "transport.password_file=/secrets/dashboard.password"]

  actor:
    environment:
      BPP_TRANSPORT__CONNECT: '["tls/router:7447"]'
      BPP_TRANSPORT__ZENOH_CONFIG: /secrets/actor.json5
      BPP_TRANSPORT__PASSWORD_FILE: /secrets/actor.password
    volumes:
      - zenoh-secrets:/secrets:ro
    healthcheck:
      test: ["CMD", "bpp", "health", "--role", "actor", "--index", "hostname",
             "--set", "transport.zenoh_config=/secrets/dashboard.json5",
             "--set", "transport.password_file=/secrets/dashboard.password"]

  dashboard:
    environment:
      BPP_TRANSPORT__CONNECT: '["tls/router:7447"]'
      BPP_TRANSPORT__ZENOH_CONFIG: /secrets/dashboard.json5
      BPP_TRANSPORT__PASSWORD_FILE: /secrets/dashboard.password
    volumes:
      - zenoh-secrets:/secrets:ro
    healthcheck:
      test: ["CMD", "bpp", "health", "--role", "dashboard", "--timeout", "5"]

volumes:
  zenoh-secrets:
