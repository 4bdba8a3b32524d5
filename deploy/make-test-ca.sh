#!/usr/bin/env bash
# Make a test certificate authority and a router certificate for Zenoh's TLS links.
#
#   deploy/make-test-ca.sh DIR [NAME_OR_IP ...]
#
# writes into DIR (created, mode 0700):
#   ca.pem, ca.key          the test CA (clients verify the router with ca.pem: TREPANG_BUS__TLS_CA)
#   router.pem, router.key  the router's certificate and key (trepang router --tls-cert/--tls-key),
#                           CN "router", valid for localhost, 127.0.0.1 and every NAME_OR_IP given
#                           (the address clients dial: tls/10.77.0.1:7447 needs 10.77.0.1)
#
# A test CA is for tests and a bench: it lives 30 days and its key sits beside it. A vehicle
# in service gets its certificates from the operator's own CA.
set -euo pipefail

if [[ $# -lt 1 || "$1" == -h || "$1" == --help ]]; then
    sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'
    exit $([[ $# -lt 1 ]] && echo 2 || echo 0)
fi
command -v openssl >/dev/null || { echo "make-test-ca.sh: openssl is not installed" >&2; exit 1; }

dir=$1; shift
mkdir -p "$dir"
chmod 700 "$dir"
cd "$dir"

san="DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
    if [[ $name =~ ^[0-9.]+$ || $name == *:* ]]; then san+=",IP:$name"; else san+=",DNS:$name"; fi
done

umask 077
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 30 \
    -keyout ca.key -out ca.pem -subj "/CN=Trepang test CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -keyout router.key -out router.csr -subj "/CN=router" 2>/dev/null
openssl x509 -req -in router.csr -CA ca.pem -CAkey ca.key -CAcreateserial -days 30 -out router.pem \
    -extfile <(printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=%s\n' "$san") 2>/dev/null
rm -f router.csr ca.srl
chmod 644 ca.pem router.pem
echo "test CA in $dir: ca.pem, router.pem, router.key (valid for $san)"
