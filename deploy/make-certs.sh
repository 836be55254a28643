#!/usr/bin/env bash
# Make a private CA, the aggregation server's certificate and one client certificate per
# site, for mutual TLS between dvla-server and dvla-client.
#
#   deploy/make-certs.sh OUT_DIR SITE_ID [SITE_ID ...]
#
# Environment: SERVER_NAMES (comma-separated DNS names / IPs for the server certificate,
# default "localhost,127.0.0.1"), DAYS (validity, default 825).
#
# Writes OUT_DIR/server/{ca.crt,server.crt,server.key} for `dvla-server --tls-dir` and
# OUT_DIR/SITE_ID/{ca.crt,site.crt,site.key} for `dvla-client --tls-dir`. The site id is
# the certificate's common name: the server only lets a site act under the id its
# certificate names. Keys never leave OUT_DIR; hand each site its own folder only.
set -euo pipefail

if [ "$#" -lt 2 ]; then
  echo "usage: $0 OUT_DIR SITE_ID [SITE_ID ...]" >&2
  exit 2
fi
out=$1; shift
names=${SERVER_NAMES:-localhost,127.0.0.1}
days=${DAYS:-825}
mkdir -p "$out/ca" "$out/server"
umask 077

if [ ! -f "$out/ca/ca.key" ]; then
  openssl ecparam -name prime256v1 -genkey -noout -out "$out/ca/ca.key"
  openssl req -x509 -new -key "$out/ca/ca.key" -sha256 -days "$days" \
    -subj "/CN=dvla-ca" -out "$out/ca/ca.crt" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign"
fi

san=""
IFS=',' read -ra items <<< "$names"
for n in "${items[@]}"; do
  if [[ "$n" =~ ^[0-9.]+$ || "$n" == *:* ]]; then san+="IP:$n,"; else san+="DNS:$n,"; fi
done
san=${san%,}

sign() {  # sign KEY CSR CRT EXT...
  local key=$1 csr=$2 crt=$3; shift 3
  local ext; ext=$(mktemp)
  printf '%s\n' "$@" > "$ext"
  openssl x509 -req -in "$csr" -CA "$out/ca/ca.crt" -CAkey "$out/ca/ca.key" \
    -CAcreateserial -days "$days" -sha256 -extfile "$ext" -out "$crt" 2>/dev/null
  rm -f "$ext" "$csr"
}

openssl ecparam -name prime256v1 -genkey -noout -out "$out/server/server.key"
openssl req -new -key "$out/server/server.key" -subj "/CN=dvla-server" \
  -out "$out/server/server.csr"
sign "$out/server/server.key" "$out/server/server.csr" "$out/server/server.crt" \
  "subjectAltName=$san" "extendedKeyUsage=serverAuth" "keyUsage=critical,digitalSignature"
cp "$out/ca/ca.crt" "$out/server/ca.crt"

for site in "$@"; do
  if ! [[ "$site" =~ ^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$ ]]; then
    echo "site id '$site' is not valid: 1-64 of letters, digits, '_', '.', '-'" >&2
    exit 2
  fi
  mkdir -p "$out/$site"
  openssl ecparam -name prime256v1 -genkey -noout -out "$out/$site/site.key"
  openssl req -new -key "$out/$site/site.key" -subj "/CN=$site" -out "$out/$site/site.csr"
  sign "$out/$site/site.key" "$out/$site/site.csr" "$out/$site/site.crt" \
    "extendedKeyUsage=clientAuth" "keyUsage=critical,digitalSignature"
  cp "$out/ca/ca.crt" "$out/$site/ca.crt"
done
echo "wrote $out/server and $out/{$(IFS=,; echo "$*")}"
