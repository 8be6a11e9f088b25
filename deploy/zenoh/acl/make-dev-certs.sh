#!/bin/sh
# Throwaway TLS material for OmniRace links between machines: a dev CA, the router's certificate and one client
# certificate per service (CN = the service's Zenoh user name, so ACL subjects can also match `cert_common_names`).
#   deploy/zenoh/acl/make-dev-certs.sh OUTDIR [ROUTER_NAME_OR_IP ...]
# OUTDIR gets ca.pem, router.{pem,key}, <service>.{pem,key}. The keys are private: never commit them, and for a
# real vehicle make them on the machine that uses them. The router's certificate is valid for localhost,
# 127.0.0.1, `router` (the compose service name) and every name given after OUTDIR.
set -eu
[ $# -ge 1 ] || { echo "usage: $0 OUTDIR [ROUTER_NAME_OR_IP ...]" >&2; exit 2; }
out=$1; shift
mkdir -p "$out"
umask 077
days=${DAYS:-365}

san="DNS:localhost,DNS:router,IP:127.0.0.1"
for name in "$@"; do
  case $name in
    *[!0-9.]*) san="$san,DNS:$name" ;;
    *) san="$san,IP:$name" ;;
  esac
done

openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days "$days" \
  -subj "/CN=OmniRace dev CA" -keyout "$out/ca.key" -out "$out/ca.pem" 2>/dev/null

issue() {  # issue NAME SAN EXTENDED_KEY_USAGE
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$1" \
    -keyout "$out/$1.key" -out "$out/$1.csr" 2>/dev/null
  printf 'subjectAltName=%s\nextendedKeyUsage=%s\nbasicConstraints=CA:FALSE\n' "$2" "$3" > "$out/$1.ext"
  openssl x509 -req -in "$out/$1.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial -days "$days" \
    -extfile "$out/$1.ext" -out "$out/$1.pem" 2>/dev/null
  rm -f "$out/$1.csr" "$out/$1.ext"
}

issue router "$san" serverAuth,clientAuth
for service in capture handpose gesture arbiter flightlink sim console observer; do
  issue "$service" "DNS:$service" clientAuth
done
rm -f "$out/ca.srl"
chmod 644 "$out"/*.pem
echo "dev CA and certificates in $out (keep ca.key and the *.key files private)"
