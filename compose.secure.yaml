# TLS with client certificates, user/password authentication and access control for
# compose.yaml's run, with the Zenoh configs of deploy/zenoh/ (docs/security.md):
#
#   docker compose -f compose.yaml -f compose.secure.yaml up --build
#
# The one-shot service `secrets` makes the run's credentials with the image itself
# (python -m services.secure), on the first `up` only, into the volume `zenoh-secrets`
# at /run/secrets/bpp: a CA, the router's certificate for the name `router` (and loopback,
# for a check from the router's own container, as tests/test_deploy.py runs it) and each role's
# client certificate, a password per role and the router's dictionary of them (every file
# mode 0600, owned by the image's user 10001; the CA's key is not kept). So no host needs
# Python or openssl. `docker compose down -v` deletes them with the run's volumes, and the
# next `up` makes new ones.
#
# The router then listens on TLS only and admits the roles learner, actor and dashboard,
# each by its certificate and password; its access-control list (default deny) lets actors
# put transitions, episodes and their own metrics, the learner put weights and its
# metrics, and the dashboard only subscribe. Each service runs with its own role's files.
# The healthchecks log in as the dashboard, the role that may only subscribe: the learner's
# check must receive the learner's metrics, which the learner's own role may only send.

services:
  secrets:
    image: ${BPP_IMAGE:-bpp:latest}
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        test -f /run/secrets/bpp/users.txt
        || exec python -m services.secure /run/secrets/bpp --host router --host localhost
        --host 127.0.0.1
    volumes:
      - zenoh-secrets:/run/secrets/bpp
    restart: "no"

  router:
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--zenoh-config", "/etc/bpp/zenoh/router.json5"]
    environment: &secure-connect
      BPP_TRANSPORT__CONNECT: '["tls/router:7447"]'
    volumes: &secure-volumes
      - ./deploy/zenoh:/etc/bpp/zenoh:ro
      - zenoh-secrets:/run/secrets/bpp:ro
    depends_on:
      secrets:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "bpp", "health", "--role", "router", "--timeout", "5",
             "--set", "transport.zenoh_config=/etc/bpp/zenoh/dashboard.json5",
             "--set", "transport.credentials_file=/run/secrets/bpp/dashboard.credentials"]

  learner:
    environment:
      <<: *secure-connect
      BPP_TRANSPORT__ZENOH_CONFIG: /etc/bpp/zenoh/learner.json5
      BPP_TRANSPORT__CREDENTIALS_FILE: /run/secrets/bpp/learner.credentials
    volumes: *secure-volumes
    healthcheck:
      test: ["CMD", "bpp", "health", "--role", "learner", "--timeout", "20",
             "--set", "transport.zenoh_config=/etc/bpp/zenoh/dashboard.json5",
             "--set", "transport.credentials_file=/run/secrets/bpp/dashboard.credentials"]

  actor:
    environment:
      <<: *secure-connect
      BPP_TRANSPORT__ZENOH_CONFIG: /etc/bpp/zenoh/actor.json5
      BPP_TRANSPORT__CREDENTIALS_FILE: /run/secrets/bpp/actor.credentials
    volumes: *secure-volumes
    healthcheck:
      test: ["CMD", "bpp", "health", "--role", "actor", "--index", "hostname",
             "--set", "transport.zenoh_config=/etc/bpp/zenoh/dashboard.json5",
             "--set", "transport.credentials_file=/run/secrets/bpp/dashboard.credentials"]

  dashboard:
    environment:
      <<: *secure-connect
      BPP_TRANSPORT__ZENOH_CONFIG: /etc/bpp/zenoh/dashboard.json5
      BPP_TRANSPORT__CREDENTIALS_FILE: /run/secrets/bpp/dashboard.credentials
    volumes: *secure-volumes

volumes:
  zenoh-secrets:
