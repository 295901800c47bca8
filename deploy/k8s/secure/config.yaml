# Every pod connects to the router over TLS.
apiVersion: v1
kind: ConfigMap
metadata:
  name: bpp-env
data:
  BPP_TRANSPORT__CONNECT: '["tls/bpp-router:7447"]'
