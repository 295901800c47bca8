# The Zenoh router every pod connects to (Service bpp-router, tcp/bpp-router:7447).
# To join a router on another host or cluster into the same run, add its endpoint:
#   args: [router, --listen, tcp/0.0.0.0:7447, --connect, tcp/<other router>:7447]
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bpp-router
  labels:
    app.kubernetes.io/name: bpp-router
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: bpp-router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: bpp-router
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: router
          image: bpp:latest
          imagePullPolicy: IfNotPresent
          args: ["router", "--listen", "tcp/0.0.0.0:7447"]
          envFrom:
            - configMapRef:
                name: bpp-env
          volumeMounts:
            - name: config
              mountPath: /etc/bpp
              readOnly: true
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          resources:
            requests:
              cpu: "500m"
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 1Gi
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 5
          livenessProbe:
            exec:
              command: ["bpp", "health", "--role", "router", "--timeout", "5"]
            initialDelaySeconds: 30
            periodSeconds: 30
            timeoutSeconds: 30
            failureThreshold: 3
      volumes:
        - name: config
          configMap:
            name: bpp-config
---
apiVersion: v1
kind: Service
metadata:
  name: bpp-router
  labels:
    app.kubernetes.io/name: bpp-router
spec:
  selector:
    app.kubernetes.io/name: bpp-router
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
      protocol: TCP
