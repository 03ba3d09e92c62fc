#!/usr/bin/env bash
# Make a TEST certificate authority and one certificate per BRIS identity, for Zenoh mutual TLS.
#
#   deploy/certs/make-test-certs.sh OUT_DIR [IDENTITY ...]
#
# OUT_DIR/ca/ca.pem, ca.key      the CA; keep ca.key off the rig (it signs every identity)
# OUT_DIR/<identity>/ca.pem      the CA certificate every node trusts (root_ca_certificate)
# OUT_DIR/<identity>/identity.pem  certificate, subject CN=<identity>: what access control matches
# OUT_DIR/<identity>/identity.key  its private key (PKCS#8, ECDSA P-256), mode 0600
#
# One folder per identity is what a container mounts at /etc/bris/tls (compose.yaml), and
# what a host is given: the workstation gets perception/ and console/, nothing else.
# Identities default to the router and every service that joins the deployed bus. The
# router's certificate carries the names its clients dial as subjectAltNames:
#   ROUTER_SANS="DNS:bris-jetson,IP:192.168.50.1" deploy/certs/make-test-certs.sh OUT
# (default DNS:bris-jetson,DNS:localhost,IP:127.0.0.1). An existing CA in OUT_DIR is
# reused, so an identity can be added or re-issued without touching the others; DAYS sets
# the validity (default 30).
# For a clinical rig, issue from your organisation's CA and keep the common names
# (deploy/README.md).
set -euo pipefail

if [[ $# -lt 1 || "$1" == -h || "$1" == --help ]]; then
    awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"
    exit 2
fi
out=$1
shift
identities=("$@")
if [[ ${#identities[@]} -eq 0 ]]; then
    identities=(router supervisor console estop perception tendon-driver linear-driver
        arm-driver camera joystick teleop mpc shape-sensing recorder sim)
fi
days=${DAYS:-30}
router_sans=${ROUTER_SANS:-DNS:bris-jetson,DNS:localhost,IP:127.0.0.1}

for name in "${identities[@]}"; do
    if [[ ! "$name" =~ ^[a-z0-9][a-z0-9-]*$ || "$name" == ca ]]; then
        echo "make-test-certs: identity '$name': use lower-case letters, digits and '-' (not 'ca')" >&2
        exit 2
    fi
done

umask 077
mkdir -p "$out/ca"
chmod 0755 "$out"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

if [[ ! -f "$out/ca/ca.pem" || ! -f "$out/ca/ca.key" ]]; then
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/ca/ca.key" 2>/dev/null
    openssl req -x509 -new -key "$out/ca/ca.key" -sha256 -days "$days" \
        -subj "/O=BRIS test/CN=BRIS test CA" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -addext "subjectKeyIdentifier=hash" \
        -out "$out/ca/ca.pem"
    chmod 0644 "$out/ca/ca.pem"
    echo "made CA $out/ca/ca.pem" >&2
fi

for name in "${identities[@]}"; do
    # rustls (Zenoh's TLS) checks a server's name against subjectAltName, never the CN;
    # every certificate names its identity as a DNS name too.
    sans="DNS:$name"
    [[ "$name" == router ]] && sans="$sans,$router_sans"
    cat >"$work/$name.ext" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$sans
subjectKeyIdentifier=hash
authorityKeyIdentifier=keyid
EXT
    dir="$out/$name"
    mkdir -p "$dir"
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$dir/identity.key" 2>/dev/null
    openssl req -new -key "$dir/identity.key" -subj "/O=BRIS test/CN=$name" -out "$work/$name.csr"
    openssl x509 -req -in "$work/$name.csr" -CA "$out/ca/ca.pem" -CAkey "$out/ca/ca.key" \
        -CAcreateserial -CAserial "$work/ca.srl" -sha256 -days "$days" \
        -extfile "$work/$name.ext" -out "$dir/identity.pem" 2>/dev/null
    cp "$out/ca/ca.pem" "$dir/ca.pem"
    # Containers may run as another user: certificates readable, the key only by its owner
    # (compose mounts the folder read-only; chown it to the container's user on a rig).
    chmod 0755 "$dir"
    chmod 0644 "$dir/identity.pem" "$dir/ca.pem"
    echo "made $dir (CN=$name, $sans)" >&2
done
