# relight on Kubernetes: the coordinator as a Job (rescheduled pods resume from the PVC's
# checkpoint), a Service in front of it, workers as a Deployment (scale at will), the token as
# a Secret. Apply:  kubectl apply -f deploy/kubernetes/relight.yaml   (after creating the Secret)
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: relight-out
  labels:
    app.kubernetes.io/name: relight
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 2Gi
---
apiVersion: v1
kind: Service
metadata:
  name: relight-coordinator
  labels:
    app.kubernetes.io/name: relight
spec:
  selector:
    app.kubernetes.io/name: relight
    app.kubernetes.io/component: coordinator
  ports:
    - name: grpc
      port: 7878
      targetPort: 7878
    - name: metrics
      port: 9100
      targetPort: 9100
---
apiVersion: batch/v1
kind: Job
metadata:
  name: relight-coordinator
  labels:
    app.kubernetes.io/name: relight
    app.kubernetes.io/component: coordinator
spec:
  backoffLimit: 20
  template:
    metadata:
      labels:
        app.kubernetes.io/name: relight
        app.kubernetes.io/component: coordinator
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
    spec:
      restartPolicy: OnFailure
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: coordinator
          image: relight:latest
          imagePullPolicy: IfNotPresent
          command:
            - relight
            - serve
            - /scenes/cornell/job.toml
            - --out
            - /out
            - --listen
            - 0.0.0.0:7878
            - --token-file
            - /run/secrets/relight/token
            - --metrics
            - 0.0.0.0:9100
            - --resume
            - --quiet
          ports:
            - name: grpc
              containerPort: 7878
            - name: metrics
              containerPort: 9100
          readinessProbe:
            grpc:
              port: 7878
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 7878
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
            limits:
              memory: 4Gi
          volumeMounts:
            - name: out
              mountPath: /out
            - name: token
              mountPath: /run/secrets/relight
              readOnly: true
      volumes:
        - name: out
          persistentVolumeClaim:
            claimName: relight-out
        - name: token
          secret:
            secretName: relight-token
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: relight-worker
  labels:
    app.kubernetes.io/name: relight
    app.kubernetes.io/component: worker
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: relight
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: relight
        app.kubernetes.io/component: worker
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: worker
          image: relight:latest
          imagePullPolicy: IfNotPresent
          command:
            - relight-worker
            - --coordinator
            - http://relight-coordinator:7878
            - --token-file
            - /run/secrets/relight/token
            - --connect-timeout
            - "300"
          resources:
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              memory: 2Gi
          volumeMounts:
            - name: token
              mountPath: /run/secrets/relight
              readOnly: true
      volumes:
        - name: token
          secret:
            secretName: relight-token
