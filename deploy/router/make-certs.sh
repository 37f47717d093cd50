#!/bin/sh
# Make a private CA, a router certificate and client certificates for fsd's TLS/mTLS routers.
#
#   deploy/router/make-certs.sh OUT_DIR ROUTER_HOST [CLIENT_NAME ...]
#
# ROUTER_HOST is the name or IP the clients put in their endpoint (tls/ROUTER_HOST:7447); it goes
# into the router certificate's subjectAltName, which zenoh checks on connect. Each CLIENT_NAME
# (default: fsd-service fsd-operator fsd-monitor) gets CLIENT_NAME.pem/.key with that common
# name, which the mTLS ACL matches (cert_common_names). Keys are written 0600; never commit them.
set -eu
out=${1:?usage: make-certs.sh OUT_DIR ROUTER_HOST [CLIENT_NAME ...]}
host=${2:?usage: make-certs.sh OUT_DIR ROUTER_HOST [CLIENT_NAME ...]}
shift 2
[ $# -gt 0 ] || set -- fsd-service fsd-operator fsd-monitor
mkdir -p "$out"
umask 077
case $host in
  *[!0-9.]*) san="DNS:$host" ;;
  *) san="IP:$host" ;;
esac
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 825 -subj "/CN=fsd-ca" \
  -keyout "$out/ca.key" -out "$out/ca.pem" 2>/dev/null
sign() {  # name cn san
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$2" -keyout "$out/$1.key" -out "$out/$1.csr" 2>/dev/null
  printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\n' "$3" > "$out/$1.ext"
  openssl x509 -req -in "$out/$1.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
    -days 825 -extfile "$out/$1.ext" -out "$out/$1.pem" 2>/dev/null
  rm -f "$out/$1.csr" "$out/$1.ext"
}
sign router "$host" "$san"
for name in "$@"; do
  sign "$name" "$name" "DNS:$name"
done
chmod 644 "$out"/*.pem
echo "wrote $out: ca.pem router.pem/.key $*"
