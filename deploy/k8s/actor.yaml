# The actors: kubectl scale deployment/bpp-actor --replicas=64
# Each pod's index comes from its hostname, the pod name bpp-actor-<hash>-<5 chars>, whose
# last part is read as a base-36 number: live pods have distinct names, so distinct indices.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bpp-actor
  labels:
    app.kubernetes.io/name: bpp-actor
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: bpp-actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: bpp-actor
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: actor
          image: bpp:latest
          imagePullPolicy: IfNotPresent
          args: ["actor", "--index", "hostname"]
          envFrom:
            - configMapRef:
                name: bpp-env
          volumeMounts:
            - name: config
              mountPath: /etc/bpp
              readOnly: true
          # One core per actor (actor.threads: 1), as the capacity figures assume.
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "1"
              memory: 2Gi
          livenessProbe:
            exec:
              command: ["bpp", "health", "--role", "actor", "--index", "hostname"]
            initialDelaySeconds: 60
            periodSeconds: 30
            timeoutSeconds: 30
            failureThreshold: 3
      volumes:
        - name: config
          configMap:
            name: bpp-config
