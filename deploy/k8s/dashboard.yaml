# The live dashboard: kubectl port-forward service/bpp-dashboard 9090 9876, then open
# http://localhost:9090. Its recording goes to its own volume (bpp-dashboard).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bpp-dashboard
  labels:
    app.kubernetes.io/name: bpp-dashboard
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: bpp-dashboard
  template:
    metadata:
      labels:
        app.kubernetes.io/name: bpp-dashboard
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: dashboard
          image: bpp:latest
          imagePullPolicy: IfNotPresent
          args:
            - dashboard
            - --run
            - $(BPP_RUN_ID)
            - --serve
            - --grpc-port
            - "9876"
            - --web-port
            - "9090"
            - --save
            - /runs/$(BPP_RUN_ID)/dashboard-live.rrd
          envFrom:
            - configMapRef:
                name: bpp-env
          volumeMounts:
            - name: config
              mountPath: /etc/bpp
              readOnly: true
            - name: runs
              mountPath: /runs
          ports:
            - name: web
              containerPort: 9090
            - name: grpc
              containerPort: 9876
          resources:
            requests:
              cpu: "500m"
              memory: 1Gi
            limits:
              cpu: "1"
              memory: 2Gi
          livenessProbe:
            exec:
              command: ["bpp", "health", "--role", "dashboard", "--timeout", "5"]
            initialDelaySeconds: 30
            periodSeconds: 30
            timeoutSeconds: 30
            failureThreshold: 3
      volumes:
        - name: config
          configMap:
            name: bpp-config
        - name: runs
          persistentVolumeClaim:
            claimName: bpp-dashboard
---
apiVersion: v1
kind: Service
metadata:
  name: bpp-dashboard
  labels:
    app.kubernetes.io/name: bpp-dashboard
spec:
  selector:
    app.kubernetes.io/name: bpp-dashboard
  ports:
    - name: web
      port: 9090
      targetPort: web
    - name: grpc
      port: 9876
      targetPort: grpc
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: bpp-dashboard
  labels:
    app.kubernetes.io/name: bpp-dashboard
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 1Gi
