# The shared token. Prefer: kubectl create secret generic relight-token --from-file=token=./token
apiVersion: v1
kind: Secret
metadata:
  name: relight-token
  labels:
    app.kubernetes.io/name: relight
type: Opaque
stringData:
  token: replace-with-the-output-of-openssl-rand-hex-32
