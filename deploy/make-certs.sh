#!/usr/bin/env bash
# Self-signed TLS files for a trial: a CA (ca.pem) and one certificate and key (cert.pem, key.pem) signed by it,
# valid for the names given (default: this host, localhost, 127.0.0.1), that scheduler, workers and client share.
#   deploy/make-certs.sh DIR [NAME_OR_IP ...]
# Use them with deploy/start-cluster.sh (TLS_DIR=DIR) and configs/tls.yaml (cluster.tls-ca-file, tls-cert,
# tls-key). For production use certificates from your site's CA; keep key.pem readable by you only.
set -euo pipefail
dir="${1:?usage: $0 DIR [NAME_OR_IP ...]}"
shift
names=("$@")
[ ${#names[@]} -gt 0 ] || names=("$(hostname -f 2>/dev/null || hostname)" localhost 127.0.0.1)
san=""
for n in "${names[@]}"; do
  if [[ "$n" =~ ^[0-9.]+$ || "$n" == *:* ]]; then san+="IP:$n,"; else san+="DNS:$n,"; fi
done
san="${san%,}"
mkdir -p "$dir"
umask 077
openssl req -x509 -newkey rsa:2048 -nodes -days 30 -subj "/CN=btfdist trial CA" \
  -keyout "$dir/ca-key.pem" -out "$dir/ca.pem" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=${names[0]}" -keyout "$dir/key.pem" -out "$dir/cert.csr" 2>/dev/null
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth,clientAuth\n' "$san" > "$dir/ext.cnf"
openssl x509 -req -in "$dir/cert.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca-key.pem" -CAcreateserial -days 30 \
  -extfile "$dir/ext.cnf" -out "$dir/cert.pem" 2>/dev/null
rm -f "$dir/cert.csr" "$dir/ext.cnf" "$dir/ca.srl"
chmod 644 "$dir/ca.pem" "$dir/cert.pem"
echo "wrote $dir/ca.pem, $dir/cert.pem, $dir/key.pem for $san"
