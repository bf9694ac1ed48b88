#!/usr/bin/env bash
# Make a private CA, a router certificate and a password dictionary in ./secrets.
# Usage: deploy/zenoh/make-secrets.sh OUTDIR ROUTER_HOSTNAME [ROUTER_IP]
set -euo pipefail
out=${1:?output folder}; host=${2:?router hostname}; ip=${3:-127.0.0.1}
mkdir -p "$out"; cd "$out"
openssl req -x509 -newkey rsa:2048 -nodes -days 365 -subj "/CN=pomona-ca" \
    -keyout ca.key -out ca.crt 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=$host" -keyout router.key -out router.csr 2>/dev/null
printf "subjectAltName=DNS:%s,DNS:localhost,IP:%s,IP:127.0.0.1\n" "$host" "$ip" > san.ext
openssl x509 -req -in router.csr -CA ca.crt -CAkey ca.key -CAcreateserial -days 365 \
    -extfile san.ext -out router.crt 2>/dev/null
rm -f router.csr san.ext ca.srl
if [ ! -f users.txt ]; then
    printf "robot:%s\ndashboard:%s\n" "$(openssl rand -hex 16)" "$(openssl rand -hex 16)" > users.txt
fi
chmod 600 ca.key router.key users.txt
echo "secrets written to $(pwd)"
