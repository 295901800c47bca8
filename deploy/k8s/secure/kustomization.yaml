# The run of deploy/k8s with TLS, passwords and access control (docs/security.md):
#
#   python -m services.secure secrets/ --per-role --mount /run/secrets/bpp \
#       --host bpp-router --host localhost --host 127.0.0.1
#   for identity in router learner actor dashboard; do
#       kubectl create secret generic bpp-zenoh-$identity --from-file=secrets/$identity/
#   done
#   kubectl apply -k deploy/k8s/secure
#
# One Secret per identity, each mounted (read-only) at /run/secrets/bpp in its own pods
# only: an actor's pod holds the CA certificate and the actor's certificate, key, password
# and Zenoh config, and nothing of the learner's, the dashboard's or the router's. The
# router's Service name, bpp-router, must be on its certificate (--host bpp-router).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../
patches:
  - path: config.yaml
  - path: router.yaml
  - path: learner.yaml
  - path: actor.yaml
  - path: dashboard.yaml
