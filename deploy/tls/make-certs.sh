#!/usr/bin/env bash
# Make a private CA and one certificate per role for svvla's mutual-TLS Zenoh configs.
#   deploy/tls/make-certs.sh [OUTDIR] [ROUTER_HOST]...
# OUTDIR defaults to ./certs; the router's certificate names localhost, 127.0.0.1 and every
# ROUTER_HOST given (the names edges and planners use in their tls/HOST:PORT endpoints).
# Roles are told apart by the certificate's common name, which the router's access control reads:
# svvla-router, svvla-planner, svvla-edge. Keep ca.key offline; hand each machine only its pair.
set -euo pipefail
out=${1:-certs}
shift || true
mkdir -p "$out"
cd "$out"
days=825

openssl req -x509 -newkey rsa:2048 -nodes -keyout ca.key -out ca.pem -days "$days" \
  -subj "/CN=svvla-ca" -addext "basicConstraints=critical,CA:TRUE" \
  -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null

san="DNS:localhost,IP:127.0.0.1"
for host in "$@"; do
  if [[ $host =~ ^[0-9.]+$ ]]; then san+=",IP:$host"; else san+=",DNS:$host"; fi
done

leaf() {  # leaf NAME CN SAN
  cat > "$1.ext" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$3
EXT
  openssl req -newkey rsa:2048 -nodes -keyout "$1.key" -out "$1.csr" -subj "/CN=$2" 2>/dev/null
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -out "$1.pem" \
    -days "$days" -extfile "$1.ext" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
leaf router svvla-router "$san"
leaf planner svvla-planner "DNS:svvla-planner"
leaf edge svvla-edge "DNS:svvla-edge"
chmod 600 ./*.key
rm -f ca.srl
echo "certificates in $(pwd): ca.pem, router/planner/edge .pem + .key"
