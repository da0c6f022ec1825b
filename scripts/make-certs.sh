#!/usr/bin/env bash
# Certificates for the secure deployment (docs/security.md), with openssl:
#   bash scripts/make-certs.sh [DIR] [FOLLOWERS] [ROUTER_NAME...]
# The fleet is $FORMATION_FLEET (default: default); run it once per fleet with the same DIR to
# add a fleet under the same CA.
#
# DIR (default certs/) gets:
#   ca.pem, ca.key                 the CA: keep ca.key on this machine, it never goes to a host
#   router/{ca,cert,key}.pem       the router's (names ROUTER_NAME..., default router and localhost,
#                                  plus 127.0.0.1)
#   <fleet>/<role>/{ca,cert,key}.pem  one folder per service, its certificate's common name
#                                  <role>.<fleet>: world planner leader recorder tool operator
#                                  observer bridge follower-1..FOLLOWERS (default 5)
# Give each host (or container) only its own folder: the CA's certificate, its certificate and
# its key, nothing of another role's. Certificates already there are kept (run it again with a
# larger FOLLOWERS to add robots, or with another FORMATION_FLEET to add a fleet).
set -euo pipefail
dir=${1:-certs}
followers=${2:-5}
shift $(( $# > 2 ? 2 : $# ))
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(router localhost)
fleet=${FORMATION_FLEET:-default}
command -v openssl >/dev/null || { echo "make-certs: openssl is not installed" >&2; exit 2; }
[[ "$followers" =~ ^[0-9]+$ ]] || { echo "make-certs: FOLLOWERS must be a number, got $followers" >&2; exit 2; }
[[ "$fleet" =~ ^[A-Za-z0-9_.-]+$ ]] || { echo "make-certs: the fleet name '$fleet' is not one key chunk (letters, digits, '_', '-', '.')" >&2; exit 2; }
mkdir -p "$dir"
cd "$dir"
days=825
ec() {  # a private key, readable by its owner only
  (umask 077 && openssl ecparam -name prime256v1 -genkey -noout -out "$1.tmp" && openssl pkcs8 -topk8 -nocrypt -in "$1.tmp" -out "$1") && rm "$1.tmp"
}
if [ ! -f ca.pem ]; then
  ec ca.key
  openssl req -x509 -new -key ca.key -sha256 -days "$days" -subj "/CN=formation CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" -out ca.pem
fi
issue() {  # issue FOLDER CN EXT: FOLDER/{ca,cert,key}.pem
  mkdir -p "$1"
  ec "$1/key.pem"
  openssl req -new -key "$1/key.pem" -subj "/CN=$2" -out "$1/cert.csr"
  printf '%s\n' "$3" > "$1/cert.ext"
  openssl x509 -req -in "$1/cert.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$days" -sha256 -extfile "$1/cert.ext" \
    -out "$1/cert.pem" 2>/dev/null
  rm -f "$1/cert.csr" "$1/cert.ext"
  cp ca.pem "$1/ca.pem"
  chmod 644 "$1/ca.pem" "$1/cert.pem"
}
if [ ! -f router/cert.pem ]; then
  san=$(printf 'DNS:%s,' "${names[@]}")IP:127.0.0.1
  issue router router "basicConstraints=CA:FALSE
extendedKeyUsage=serverAuth
subjectAltName=$san"
fi
made=()
for role in world planner leader recorder tool operator observer bridge $(seq -f 'follower-%g' 1 "$followers"); do
  [ -f "$fleet/$role/cert.pem" ] && continue  # kept: run again with more FOLLOWERS for new robots only
  issue "$fleet/$role" "$role.$fleet" "basicConstraints=CA:FALSE
extendedKeyUsage=clientAuth"
  made+=("$role")
done
echo "certificates in $(pwd): ca.pem (ca.key stays here), router/, and $fleet/<role>/; made now: ${made[*]:-none (all there)}"
