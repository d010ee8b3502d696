# A running scheduler that speaks TLS (deploy/make-certs.sh makes a CA and a certificate for a trial;
# deploy/start-cluster.sh starts scheduler and workers with them when TLS_DIR is set).
btfdist:
  job:
    input: ~/btf/raw.zarr
    output: ~/btf/compressed.zarr
  compress:
    k: 120
  cluster:
    scheduler-file: ~/btfdist-scheduler.json     # its address starts with tls://
    timeout: 30
    tls-ca-file: ~/btfdist-tls/ca.pem
    tls-cert: ~/btfdist-tls/cert.pem
    tls-key: ~/btfdist-tls/key.pem
