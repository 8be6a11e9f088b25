#!/bin/sh
# The secrets of an OmniRace deployment, made on the machine that uses them and never committed.
set -eu

SERVICES="capture handpose gesture arbiter flightlink sim console observer"
here=$(cd "$(dirname "$0")" && pwd)

usage() {
  cat <<EOF
usage: $0 [--out DIR] [ROUTER_NAME_OR_IP ...]

Makes, into DIR (default: $here/credentials, which the compose files mount; gitignored):
  passwords/<user>      one password per service user, on one line (OMNIRACE_SECRET_FILE of that service)
  dictionary.txt        the router's user:password dictionary (transport/auth/usrpwd/dictionary_file)
  tls/ca.pem, ca.key    a certificate authority of this deployment (keep ca.key off the vehicle)
  tls/router.pem, .key  the router's certificate: valid for localhost, 127.0.0.1, \`router\` and every
                        ROUTER_NAME_OR_IP given (the name or address clients on other machines connect to)
  tls/<user>.pem, .key  one client certificate per user, its common name the user's name: the secure
                        router's access rules match these names (cert_common_names)
Users: $SERVICES.

Idempotent: a file that exists is kept, only missing ones are made (a certificate is issued again only if
its key is missing). Delete DIR, or one file, to make it anew (tls/router.* to add a ROUTER_NAME_OR_IP). DAYS (environment) sets the certificates'
validity, 365 by default.
EOF
}

out=$here/credentials
while [ $# -gt 0 ]; do
  case $1 in
    -h|--help) usage; exit 0 ;;
    --out) [ $# -ge 2 ] || { echo "$0: --out needs a directory" >&2; exit 2; }; out=$2; shift 2 ;;
    --out=*) out=${1#--out=}; shift ;;
    --) shift; break ;;
    -*) echo "$0: unknown option $1 (see --help)" >&2; exit 2 ;;
    *) break ;;
  esac
done
command -v openssl >/dev/null || { echo "$0: openssl is needed (apt-get install openssl)" >&2; exit 1; }

umask 077
days=${DAYS:-365}
mkdir -p "$out/passwords" "$out/tls"

made=0
for user in $SERVICES; do
  if [ ! -s "$out/passwords/$user" ]; then
    openssl rand -hex 24 > "$out/passwords/$user"
    made=$((made + 1))
  fi
done
# the dictionary always follows the password files, so that a regenerated password is the one the router knows
dict=$out/dictionary.txt.new
: > "$dict"
for user in $SERVICES; do
  printf '%s:%s\n' "$user" "$(cat "$out/passwords/$user")" >> "$dict"
done
mv "$dict" "$out/dictionary.txt"

san="DNS:localhost,DNS:router,IP:127.0.0.1"
for name in "$@"; do
  case $name in
    *[!0-9.]*) san="$san,DNS:$name" ;;
    *) san="$san,IP:$name" ;;
  esac
done

tls=$out/tls
if [ ! -s "$tls/ca.key" ] || [ ! -s "$tls/ca.pem" ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days "$days" \
    -subj "/CN=OmniRace CA $(hostname 2>/dev/null || echo local)" -keyout "$tls/ca.key" -out "$tls/ca.pem" 2>/dev/null
  # certificates of a previous CA no longer verify: issue them all again
  for f in "$tls"/*.key; do
    [ "$f" = "$tls/ca.key" ] || rm -f "$f" "${f%.key}.pem"
  done
  made=$((made + 1))
fi

issue() {  # issue NAME SUBJECT_ALT_NAMES EXTENDED_KEY_USAGE
  [ -s "$tls/$1.key" ] && [ -s "$tls/$1.pem" ] && return 0
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$1" \
    -keyout "$tls/$1.key" -out "$tls/$1.csr" 2>/dev/null
  printf 'subjectAltName=%s\nextendedKeyUsage=%s\nbasicConstraints=CA:FALSE\n' "$2" "$3" > "$tls/$1.ext"
  openssl x509 -req -in "$tls/$1.csr" -CA "$tls/ca.pem" -CAkey "$tls/ca.key" -CAcreateserial -days "$days" \
    -extfile "$tls/$1.ext" -out "$tls/$1.pem" 2>/dev/null
  rm -f "$tls/$1.csr" "$tls/$1.ext"
  made=$((made + 1))
}

issue router "$san" serverAuth,clientAuth
for user in $SERVICES; do
  issue "$user" "DNS:$user" clientAuth
done
rm -f "$tls/ca.srl"
chmod 644 "$tls"/*.pem
echo "credentials in $out: $made made, the rest kept (keep tls/ca.key, tls/*.key and passwords/ private)"
