# TLS with client certificates, user/password authentication and access control for
# compose.yaml's run, with the Zenoh configs of deploy/zenoh/ (docs/security.md):
#
#   docker compose -f compose.yaml -f compose.secure.yaml up --build
#
# The one-shot service `secrets` makes the run's credentials with the image itself
# (python -m services.secure --per-role), so no host needs Python or openssl: a CA, the
# router's certificate for the name `router` (and loopback, for a check from the router's
# own container, as tests/test_deploy.py runs it), each role's client certificate, a
# password per role and the router's dictionary of them (every file mode 0600, owned by the
# image's user 10001; the CA's key is not kept). Each identity's files go to its own volume,
# and each service mounts only its own at /run/secrets/bpp: an actor's container holds the
# CA certificate and the actor's certificate, key and password, and nothing of the learner's,
# the dashboard's or the router's (tests/test_deploy.py checks this file by file).
#
# Lifetime: the certificates are valid for BPP_CERT_LIFETIME (default 30d). Every `up` runs
# `secrets` again, which keeps the set while it is valid for more than BPP_CERT_RENEW_BEFORE
# (default 7d) and otherwise makes a new one; the services read theirs when they (re)start.
# So `docker compose -f compose.yaml -f compose.secure.yaml up -d --force-recreate` within
# the last week rotates them (docs/security.md, "Certificate lifetime and rotation").
# `docker compose down -v` deletes them with the run's volumes.
#
# The router then listens on TLS only and admits the roles learner, actor and dashboard,
# each by its certificate and password; its access-control list (default deny) lets actors
# put transitions, episodes and their own metrics, the learner put weights and its
# metrics, and the dashboard only subscribe. Each healthcheck (compose.yaml's) logs in as
# its own service's role; the router's as the router, which the ACL lets do nothing else.

services:
  secrets:
    image: ${BPP_IMAGE:-bpp:latest}
    entrypoint: ["python", "-m", "services.secure"]
    command: ["/run/secrets/bpp", "--per-role", "--mount", "/run/secrets/bpp",
              "--host", "router", "--host", "localhost", "--host", "127.0.0.1",
              "--lifetime", "${BPP_CERT_LIFETIME:-30d}",
              "--renew-before", "${BPP_CERT_RENEW_BEFORE:-7d}"]
    # The only container that holds every identity's files, while it makes them.
    volumes:
      - zenoh-router:/run/secrets/bpp/router
      - zenoh-learner:/run/secrets/bpp/learner
      - zenoh-actor:/run/secrets/bpp/actor
      - zenoh-dashboard:/run/secrets/bpp/dashboard
    restart: "no"

  router:
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--zenoh-config", "/etc/bpp/zenoh/router.json5"]
    environment:
      BPP_TRANSPORT__CONNECT: '["tls/router:7447"]'
      # For its healthcheck: the router logs in as itself.
      BPP_TRANSPORT__ZENOH_CONFIG: /etc/bpp/zenoh/router-client.json5
      BPP_TRANSPORT__CREDENTIALS_FILE: /run/secrets/bpp/router.credentials
    volumes:
      - ./deploy/zenoh:/etc/bpp/zenoh:ro
      - zenoh-router:/run/secrets/bpp:ro
    depends_on:
      secrets:
        condition: service_completed_successfully

  learner:
    environment:
      BPP_TRANSPORT__CONNECT: '["tls/router:7447"]'
      BPP_TRANSPORT__ZENOH_CONFIG: /etc/bpp/zenoh/learner.json5
      BPP_TRANSPORT__CREDENTIALS_FILE: /run/secrets/bpp/learner.credentials
    volumes:
      - ./deploy/zenoh:/etc/bpp/zenoh:ro
      - zenoh-learner:/run/secrets/bpp:ro

  actor:
    environment:
      BPP_TRANSPORT__CONNECT: '["tls/router:7447"]'
      BPP_TRANSPORT__ZENOH_CONFIG: /etc/bpp/zenoh/actor.json5
      BPP_TRANSPORT__CREDENTIALS_FILE: /run/secrets/bpp/actor.credentials
    volumes:
      - ./deploy/zenoh:/etc/bpp/zenoh:ro
      - zenoh-actor:/run/secrets/bpp:ro

  dashboard:
    environment:
      BPP_TRANSPORT__CONNECT: '["tls/router:7447"]'
      BPP_TRANSPORT__ZENOH_CONFIG: /etc/bpp/zenoh/dashboard.json5
      BPP_TRANSPORT__CREDENTIALS_FILE: /run/secrets/bpp/dashboard.credentials
    volumes:
      - ./deploy/zenoh:/etc/bpp/zenoh:ro
      - zenoh-dashboard:/run/secrets/bpp:ro

volumes:
  zenoh-router:
  zenoh-learner:
  zenoh-actor:
  zenoh-dashboard:
