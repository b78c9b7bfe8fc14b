# visage on Kubernetes: a Deployment of replicas sharing one S3 bucket, a Service, and an ingress-nginx
# Ingress that hashes the session id consistently (the map is in ingress-nginx-configmap.yaml).
#   kubectl apply -f deploy/k8s/
# Sizing (from `cargo run --release --bin bench`): a 13k-vertex session's factor is about 15 MB and a
# frame costs 3-7 ms of one core; the memory budget VISAGE_MAX_SESSION_BYTES (1.5 GiB here, about 100
# such sessions hot per replica) plus about 300 MB of working set makes the request; the limit leaves
# room for a burst of clip encodings (bounded by VISAGE_MAX_OUTPUT_BYTES per request).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: visage
  labels: {app: visage}
spec:
  replicas: 3
  selector:
    matchLabels: {app: visage}
  template:
    metadata:
      labels: {app: visage}
    spec:
      terminationGracePeriodSeconds: 30
      containers:
        - name: visage
          image: visage:latest
          ports:
            - {name: http, containerPort: 8080}
          env:
            - {name: VISAGE_ADDR, value: "0.0.0.0:8080"}
            - {name: VISAGE_STORE, value: "s3://visage-sessions/prod"}
            - {name: VISAGE_MAX_SESSION_BYTES, value: "1610612736"}
            - {name: VISAGE_DRAIN_SECS, value: "5"}
            # API keys (docs/security.md): `visage key --tenant NAME` prints a key and its line;
            # kubectl create secret generic visage-keys --from-file=keys=./keys
            - {name: VISAGE_API_KEYS_FILE, value: /etc/visage/keys}
            - {name: AWS_DEFAULT_REGION, value: "eu-west-1"}
          envFrom:
            # AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, or use IRSA (AWS_WEB_IDENTITY_TOKEN_FILE)
            - secretRef: {name: visage-s3, optional: true}
          volumeMounts:
            # a Secret volume is updated in place when the Secret changes; the file is re-read every 10 s
            - {name: keys, mountPath: /etc/visage, readOnly: true}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 3Gi}
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            failureThreshold: 1
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            failureThreshold: 3
      volumes:
        - name: keys
          secret: {secretName: visage-keys}
---
apiVersion: v1
kind: Service
metadata:
  name: visage
spec:
  selector: {app: visage}
  ports:
    - {name: http, port: 8080, targetPort: http}
---
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: visage
  annotations:
    # consistent hashing on the session id of /v1/sessions/{id}/... ($visage_session: see the ConfigMap)
    nginx.ingress.kubernetes.io/upstream-hash-by: "$visage_session"
    nginx.ingress.kubernetes.io/proxy-body-size: "64m"
    nginx.ingress.kubernetes.io/proxy-read-timeout: "130"
    nginx.ingress.kubernetes.io/proxy-next-upstream: "error timeout http_502 http_504"
    nginx.ingress.kubernetes.io/proxy-next-upstream-tries: "3"
spec:
  ingressClassName: nginx
  rules:
    - http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: visage
                port: {name: http}
