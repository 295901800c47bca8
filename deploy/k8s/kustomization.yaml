# One run of the service on Kubernetes: kubectl apply -k deploy/k8s
#
# Point `images` at the registry you pushed deploy/Dockerfile's image to, e.g.
#   images: [{name: bpp, newName: registry.example.com/bpp, newTag: "0.1.0"}]
# and scale the actors with: kubectl scale deployment/bpp-actor --replicas=64
# With TLS, passwords and access control, one Secret per role: deploy/k8s/secure
# (docs/security.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: bpp
resources:
  - config.yaml
  - router.yaml
  - learner.yaml
  - actor.yaml
  - dashboard.yaml
