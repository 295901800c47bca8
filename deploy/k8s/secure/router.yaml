# The router: TLS only, its Zenoh config (mTLS, passwords, access control) and its own
# Secret, bpp-zenoh-router; its liveness probe logs in as the router itself, on loopback.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bpp-router
spec:
  template:
    spec:
      # Secret files are root-owned; group 10001 may read them (defaultMode 0440).
      securityContext:
        fsGroup: 10001
      containers:
        - name: router
          args: ["router", "--listen", "tls/0.0.0.0:7447", "--zenoh-config", "/run/secrets/bpp/router.json5"]
          env:
            - name: BPP_TRANSPORT__ZENOH_CONFIG
              value: /run/secrets/bpp/router-client.json5
            - name: BPP_TRANSPORT__CREDENTIALS_FILE
              value: /run/secrets/bpp/router.credentials
          volumeMounts:
            - name: zenoh
              mountPath: /run/secrets/bpp
              readOnly: true
          livenessProbe:
            exec:
              command: ["bpp", "health", "--role", "router", "--timeout", "5",
                        "--set", 'transport.connect=["tls/127.0.0.1:7447"]']
      volumes:
        - name: zenoh
          secret:
            secretName: bpp-zenoh-router
            defaultMode: 0440
