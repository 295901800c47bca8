# The learner's pods: its own Secret, bpp-zenoh-learner, and nothing of the other roles'.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: bpp-learner
spec:
  template:
    spec:
      containers:
        - name: learner
          env:
            - name: BPP_TRANSPORT__ZENOH_CONFIG
              value: /run/secrets/bpp/learner.json5
            - name: BPP_TRANSPORT__CREDENTIALS_FILE
              value: /run/secrets/bpp/learner.credentials
          volumeMounts:
            - name: zenoh
              mountPath: /run/secrets/bpp
              readOnly: true
      volumes:
        - name: zenoh
          secret:
            secretName: bpp-zenoh-learner
            defaultMode: 0440
