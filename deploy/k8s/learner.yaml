# The learner: one pod with its run directory on a PersistentVolumeClaim (runs-bpp-learner-0),
# so a restarted or rescheduled learner resumes from its newest checkpoint.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: bpp-learner
  labels:
    app.kubernetes.io/name: bpp-learner
spec:
  serviceName: bpp-learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: bpp-learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: bpp-learner
    spec:
      # SIGTERM makes the learner checkpoint, then exit 0.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: learner
          image: bpp:latest
          imagePullPolicy: IfNotPresent
          args: ["learner", "--resume-if-exists"]
          envFrom:
            - configMapRef:
                name: bpp-env
          volumeMounts:
            - name: config
              mountPath: /etc/bpp
              readOnly: true
            - name: runs
              mountPath: /runs
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              cpu: "2"
              memory: 8Gi
          # Its liveliness token, and a metrics frame from its main loop within 20 s.
          startupProbe:
            exec:
              command: ["bpp", "health", "--role", "learner", "--timeout", "20"]
            periodSeconds: 10
            timeoutSeconds: 60
            failureThreshold: 30
          livenessProbe:
            exec:
              command: ["bpp", "health", "--role", "learner", "--timeout", "20"]
            periodSeconds: 60
            timeoutSeconds: 60
            failureThreshold: 3
      volumes:
        - name: config
          configMap:
            name: bpp-config
  volumeClaimTemplates:
    - metadata:
        name: runs
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 10Gi
---
# The StatefulSet's governing Service (headless; nothing connects to the learner directly).
apiVersion: v1
kind: Service
metadata:
  name: bpp-learner
  labels:
    app.kubernetes.io/name: bpp-learner
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: bpp-learner
