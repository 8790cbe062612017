#!/usr/bin/env bash
# Make a lab certificate authority and the certificates a pi2-dist Zenoh network needs:
#   ca.pem/ca.key            the lab CA (keep ca.key offline once you are done)
#   router.pem/router.key    the router's server certificate (CN pi2-router; also used router-to-router)
#   learner.pem/learner.key  the learner's client certificate (CN pi2-learner)
#   worker.pem/worker.key    the workers' client certificate (CN pi2-worker)
#   users.txt                the router's user/password dictionary (user:password per line)
#   passwords.env            PI2_LEARNER_PASSWORD=..., PI2_WORKER_PASSWORD=..., PI2_ROUTER_PASSWORD=...
#
# Usage: deploy/make-certs.sh DIR [SAN ...]
#   SAN: extra subject alternative names of the router, e.g. DNS:router.lab IP:10.0.0.1
#        (always included: DNS:localhost DNS:pi2-router IP:127.0.0.1). Clients verify the router's
#        name, so every address or name workers dial must be listed here.
#
# An existing CA in DIR is reused (so you can re-issue leaf certificates); existing leaf files are
# overwritten. Private keys are written mode 600 and must never be committed (deploy/.gitignore).
set -euo pipefail

if [[ $# -lt 1 || "$1" == -h || "$1" == --help ]]; then
    sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'
    exit 2
fi
command -v openssl >/dev/null || { echo "make-certs: openssl not found" >&2; exit 2; }

DIR="$1"; shift
DAYS="${PI2_CERT_DAYS:-825}"
umask 077
mkdir -p "$DIR"
chmod 700 "$DIR"
cd "$DIR"

SANS="DNS:localhost,DNS:pi2-router,IP:127.0.0.1"
for s in "$@"; do
    [[ "$s" =~ ^(DNS|IP):[A-Za-z0-9.:_-]+$ ]] || { echo "make-certs: bad SAN '$s' (want DNS:name or IP:addr)" >&2; exit 2; }
    SANS="$SANS,$s"
done

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [[ ! -f ca.key || ! -f ca.pem ]]; then
    key ca.key
    openssl req -x509 -new -key ca.key -sha256 -days "$DAYS" -subj "/O=pi2-dist lab/CN=pi2-lab-ca" \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out ca.pem
fi

# leaf NAME CN EKU SANS
leaf() {
    local name="$1" cn="$2" eku="$3" san="$4" ext
    key "$name.key"
    openssl req -new -key "$name.key" -subj "/O=pi2-dist lab/CN=$cn" -out "$name.csr"
    ext="$(mktemp)"
    {
        echo "basicConstraints=critical,CA:FALSE"
        echo "keyUsage=critical,digitalSignature"
        echo "extendedKeyUsage=$eku"
        echo "subjectAltName=$san"
    } >"$ext"
    openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -sha256 -days "$DAYS" \
        -extfile "$ext" -out "$name.pem" 2>/dev/null
    rm -f "$name.csr" "$ext"
}

# The router certificate is a server certificate and, for router-to-router links, a client one.
leaf router pi2-router "serverAuth,clientAuth" "$SANS"
leaf learner pi2-learner clientAuth "DNS:pi2-learner"
leaf worker pi2-worker clientAuth "DNS:pi2-worker"
rm -f ca.srl

if [[ ! -f users.txt ]]; then
    pw() { openssl rand -hex 16; }
    L="$(pw)"; W="$(pw)"; R="$(pw)"
    printf 'pi2-learner:%s\npi2-worker:%s\npi2-router:%s\n' "$L" "$W" "$R" >users.txt
    printf 'PI2_LEARNER_PASSWORD=%s\nPI2_WORKER_PASSWORD=%s\nPI2_ROUTER_PASSWORD=%s\n' "$L" "$W" "$R" >passwords.env
fi
chmod 600 ./*.key users.txt passwords.env
chmod 644 ./*.pem
echo "make-certs: wrote CA, router, learner and worker certificates and users.txt into $(pwd)"
