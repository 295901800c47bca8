# The dashboard's pods: its own Secret, bpp-zenoh-dashboard, and nothing of the other roles'.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bpp-dashboard
spec:
  template:
    spec:
      containers:
        - name: dashboard
          env:
            - name: BPP_TRANSPORT__ZENOH_CONFIG
              value: /run/secrets/bpp/dashboard.json5
            - name: BPP_TRANSPORT__CREDENTIALS_FILE
              value: /run/secrets/bpp/dashboard.credentials
          volumeMounts:
            - name: zenoh
              mountPath: /run/secrets/bpp
              readOnly: true
      volumes:
        - name: zenoh
          secret:
            secretName: bpp-zenoh-dashboard
            defaultMode: 0440
