# The actor's pods: its own Secret, bpp-zenoh-actor, and nothing of the other roles'.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bpp-actor
spec:
  template:
    spec:
      # Secret files are root-owned; group 10001 may read them (defaultMode 0440).
      securityContext:
        fsGroup: 10001
      containers:
        - name: actor
          env:
            - name: BPP_TRANSPORT__ZENOH_CONFIG
              value: /run/secrets/bpp/actor.json5
            - name: BPP_TRANSPORT__CREDENTIALS_FILE
              value: /run/secrets/bpp/actor.credentials
          volumeMounts:
            - name: zenoh
              mountPath: /run/secrets/bpp
              readOnly: true
      volumes:
        - name: zenoh
          secret:
            secretName: bpp-zenoh-actor
            defaultMode: 0440
