#!/usr/bin/env bash
# Certificates for the secure deployment (docs/security.md), with openssl:
#   bash scripts/make-certs.sh [DIR] [FOLLOWERS] [ROUTER_NAME...]
# DIR (default certs/) gets ca.pem/ca.key, router.pem/router.key (names: ROUTER_NAME..., default
# router and localhost, plus 127.0.0.1) and one client certificate per role, whose common name is
# the role: world, planner, leader, recorder, tool, follower-1..FOLLOWERS (default 5).
# Keep ca.key off the hosts; give each host only ca.pem and its own role's pem/key.
set -euo pipefail
dir=${1:-certs}
followers=${2:-5}
shift $(( $# > 2 ? 2 : $# ))
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(router localhost)
command -v openssl >/dev/null || { echo "make-certs: openssl is not installed" >&2; exit 2; }
[[ "$followers" =~ ^[0-9]+$ ]] || { echo "make-certs: FOLLOWERS must be a number, got $followers" >&2; exit 2; }
mkdir -p "$dir"
cd "$dir"
days=825
ec() { openssl ecparam -name prime256v1 -genkey -noout -out "$1.key.tmp" && openssl pkcs8 -topk8 -nocrypt -in "$1.key.tmp" -out "$1.key" && rm "$1.key.tmp"; }
if [ ! -f ca.pem ]; then
  ec ca
  openssl req -x509 -new -key ca.key -sha256 -days "$days" -subj "/CN=formation CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" -out ca.pem
fi
issue() {  # issue CN EXT
  ec "$1"
  openssl req -new -key "$1.key" -subj "/CN=$1" -out "$1.csr"
  printf '%s\n' "$2" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$days" -sha256 -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
san=$(printf 'DNS:%s,' "${names[@]}")IP:127.0.0.1
issue router "basicConstraints=CA:FALSE
extendedKeyUsage=serverAuth
subjectAltName=$san"
for role in world planner leader recorder tool $(seq -f 'follower-%g' 1 "$followers"); do
  issue "$role" "basicConstraints=CA:FALSE
extendedKeyUsage=clientAuth"
done
chmod 600 ./*.key
echo "certificates in $(pwd): ca.pem, router.pem, and world planner leader recorder tool follower-1..$followers"
