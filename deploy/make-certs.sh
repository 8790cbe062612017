#!/usr/bin/env bash
# Make a lab certificate authority and one identity per node of a pi2-dist Zenoh network, each role
# in its own directory holding only what that host needs:
#   ca.pem, ca.key     the lab CA (ca.key stays on this admin machine; keep it offline when done)
#   router/            ca.pem, router.pem/.key (CN pi2-router), user, password, users.txt (every
#                      user:password line), acl.json5 (the access control), router.json5
#   learner/           ca.pem, learner.pem/.key (CN pi2-learner), user, password, learner.json5
#   status/            ca.pem, status.pem/.key (CN pi2-status), user, password, status.json5 -- the
#                      status reader (pi2 status --config status/status.json5) may only ask
#   workers/ID/        ca.pem, worker.pem/.key (CN pi2-worker-ID), user (pi2-worker-ID), password,
#                      worker.json5 -- worker ID may only publish results and tokens under its own id
# ROLE.json5 is the role's ready Zenoh config (deploy/install-configs.sh), naming its files where
# the directory will be on its host: INSTALL_DIR/router/, INSTALL_DIR/workers/ID/, ...
#
# Usage: deploy/make-certs.sh DIR [--workers ID,...] [--revoke ID,...] [--install-dir PATH] [SAN ...]
#   --workers ID,...    issue an identity for each worker id not issued yet (ids: 1-53 characters of
#                       A-Z a-z 0-9 _ . -, as CN pi2-worker-ID must fit 64); existing ones keep theirs
#   --revoke ID,...     remove these workers: their directory, user and access rules (then restart
#                       the router with the new router/ files)
#   --install-dir PATH  where DIR's layout sits on the hosts (default /etc/pi2; remembered in DIR)
#   SAN                 extra subject alternative names of the router, e.g. DNS:router.lab IP:10.0.0.1
#                       (always included: DNS:localhost DNS:pi2-router IP:127.0.0.1). Clients verify
#                       the router's name, so list every address or name they dial. Giving SANs
#                       re-issues the router certificate.
#
# Re-running keeps the CA and every existing certificate and password, and rewrites users.txt,
# acl.json5 and the configs. Keys, passwords and configs are mode 600: never commit them
# (deploy/.gitignore). The access control is written by pi2_dist/transport/secure.py (python3 >= 3.10,
# standard library only; PYTHON= picks the interpreter).
set -euo pipefail
export LC_ALL=C  # byte-wise character classes in the id and SAN checks

usage() { sed -n '2,27p' "$0" | sed 's/^# \{0,1\}//'; }
die() { echo "make-certs: $*" >&2; exit 2; }
[[ $# -ge 1 && "$1" != -h && "$1" != --help ]] || { usage; exit 2; }

HERE="$(cd "$(dirname "$0")" && pwd)"
ROOT="$(dirname "$HERE")"
DIR=""; INSTALL=""; SAN_ARGS=(); ADD=(); REVOKE=()

# ids ARRAY LIST: append the comma-separated worker ids of LIST to ARRAY, refusing malformed ones
ids() {
    local -n into="$1"; local id parts
    IFS=, read -ra parts <<<"$2,"  # the trailing comma keeps an empty last item visible
    [[ ${#parts[@]} -gt 0 && "$2" != *, ]] || die "bad worker id list '$2' (want ID,ID,...)"
    for id in "${parts[@]}"; do
        [[ "$id" =~ ^[A-Za-z0-9_.-]{1,53}$ && "$id" != . && "$id" != .. ]] ||
            die "bad worker id '$id' (want 1-53 characters of A-Z a-z 0-9 _ . -, not . or ..; the certificate's name pi2-worker-ID holds 64)"
        into+=("$id")
    done
}
while [[ $# -gt 0 ]]; do
    case "$1" in
        --workers|--revoke|--install-dir) [[ $# -ge 2 ]] || die "$1 needs a value"; set -- "$1=$2" "${@:3}"; continue ;;
        --workers=*) ids ADD "${1#*=}" ;;
        --revoke=*) ids REVOKE "${1#*=}" ;;
        --install-dir=*) INSTALL="${1#*=}" ;;
        -*) die "unknown option '$1' (see --help)" ;;
        *) if [[ -z "$DIR" ]]; then DIR="$1"; else SAN_ARGS+=("$1"); fi ;;
    esac
    shift
done
[[ -n "$DIR" ]] || die "no directory given (see --help)"
command -v openssl >/dev/null || die "openssl not found"
PY="${PYTHON:-python3}"
command -v "$PY" >/dev/null || die "$PY not found (it writes the router's access control; set PYTHON=)"

SANS="DNS:localhost,DNS:pi2-router,IP:127.0.0.1"
for s in ${SAN_ARGS[@]+"${SAN_ARGS[@]}"}; do
    [[ "$s" =~ ^(DNS|IP):[A-Za-z0-9.:_-]+$ ]] || die "bad SAN '$s' (want DNS:name or IP:addr)"
    SANS="$SANS,$s"
done
for id in ${REVOKE[@]+"${REVOKE[@]}"}; do
    for a in ${ADD[@]+"${ADD[@]}"}; do [[ "$a" != "$id" ]] || die "worker '$id' is both issued and revoked"; done
done

for id in ${REVOKE[@]+"${REVOKE[@]}"}; do
    [[ -d "$DIR/workers/$id" ]] || die "no worker '$id' to revoke in $DIR/workers"
done
[[ -z "$INSTALL" || "$INSTALL" == /* ]] || die "--install-dir must be an absolute path, got '$INSTALL'"

umask 077
mkdir -p "$DIR"
chmod 700 "$DIR"
cd "$DIR"
shopt -s nullglob dotglob

if [[ -n "$INSTALL" ]]; then
    printf '%s\n' "$INSTALL" >install-dir
elif [[ -f install-dir ]]; then
    INSTALL="$(cat install-dir)"
else
    INSTALL=/etc/pi2
fi

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [[ ! -f ca.key || ! -f ca.pem ]]; then
    # a new CA would orphan every certificate issued here
    [[ ! -f ca.key && ! -f ca.pem && ! -f router.pem && ! -d router ]] ||
        die "$(pwd) holds certificates but not both ca.pem and ca.key: bring the CA back (e.g. ca.key from offline) or use a new directory"
    key ca.key
    openssl req -x509 -new -key ca.key -sha256 -days "${PI2_CERT_DAYS:-825}" -subj "/O=pi2-dist lab/CN=pi2-lab-ca" \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out ca.pem
fi

# The old layout (one shared worker identity, files on top): keep the router's and learner's
# certificates and passwords in their new directories, drop the shared worker identity.
if [[ -f users.txt && ! -d router ]]; then
    for r in router learner; do
        if [[ -f $r.pem && -f $r.key ]]; then
            mkdir -p "$r"
            mv "$r.pem" "$r.key" "$r/"
            awk -v u="pi2-$r" 'index($0, u ":") == 1 { print substr($0, length(u) + 2); exit }' users.txt >"$r/password"
            [[ -s "$r/password" ]] || rm -f "$r/password"
        fi
    done
    rm -f worker.pem worker.key users.txt passwords.env
    echo "make-certs: moved router and learner files into router/ and learner/; removed the shared worker identity" >&2
fi

# leaf DIR NAME CN EKU SANS: DIR/NAME.key and DIR/NAME.pem, signed by the CA
leaf() {
    local dir="$1" name="$2" cn="$3" eku="$4" san="$5" ext
    key "$dir/$name.key"
    ext="$(mktemp)"
    {
        echo "basicConstraints=critical,CA:FALSE"
        echo "keyUsage=critical,digitalSignature"
        echo "extendedKeyUsage=$eku"
        [[ -z "$san" ]] || echo "subjectAltName=$san"
    } >"$ext"
    openssl req -new -key "$dir/$name.key" -subj "/O=pi2-dist lab/CN=$cn" |
        openssl x509 -req -CA ca.pem -CAkey ca.key -CAcreateserial -sha256 -days "${PI2_CERT_DAYS:-825}" \
            -extfile "$ext" -out "$dir/$name.pem" 2>/dev/null
    rm -f "$ext"
}
# identity DIR NAME CN EKU SANS [force]: the certificate unless it exists (or force), user, password
identity() {
    mkdir -p "$1"
    if [[ ! -f "$1/$2.pem" || ! -f "$1/$2.key" || "${6:-}" == force ]]; then leaf "$1" "$2" "$3" "$4" "$5"; fi
    printf '%s\n' "$3" >"$1/user"
    [[ -s "$1/password" ]] || openssl rand -hex 16 >"$1/password"
}

# The router certificate is a server certificate and, for router-to-router links, a client one;
# SANs given on the command line re-issue it. A worker's identity is its CN (no name to verify).
FORCE=""
[[ ${#SAN_ARGS[@]} -eq 0 ]] || FORCE=force
identity router router pi2-router "serverAuth,clientAuth" "$SANS" "$FORCE"
identity learner learner pi2-learner clientAuth "DNS:pi2-learner"
identity status status pi2-status clientAuth "DNS:pi2-status"
for id in ${ADD[@]+"${ADD[@]}"}; do
    identity "workers/$id" worker "pi2-worker-$id" clientAuth ""
done
for id in ${REVOKE[@]+"${REVOKE[@]}"}; do
    rm -rf "workers/$id"
done
rm -f ca.srl
[[ -d workers ]] && [[ -z "$(ls -A workers)" ]] && rmdir workers

WORKERS=()  # every issued worker id, sorted byte-wise (as pi2_dist.transport.secure.CertFiles lists them)
for d in workers/*/; do d="${d%/}"; WORKERS+=("${d#workers/}"); done
if [[ ${#WORKERS[@]} -gt 0 ]]; then mapfile -t WORKERS < <(printf '%s\n' "${WORKERS[@]}" | sort); fi
ROLE_DIRS=(router learner status ${WORKERS[@]+"${WORKERS[@]/#/workers/}"})
for d in "${ROLE_DIRS[@]}"; do cp ca.pem "$d/ca.pem"; done

# users.txt: every user:password (the router's dictionary); acl.json5: the rules of every worker
{
    for d in "${ROLE_DIRS[@]}"; do printf '%s:%s\n' "$(cat "$d/user")" "$(cat "$d/password")"; done
} >router/users.txt.new
mv router/users.txt.new router/users.txt
PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}" "$PY" -m pi2_dist.transport.secure acl ${WORKERS[@]+"${WORKERS[@]}"} \
    >router/acl.json5.new || die "could not write the access control ($PY -m pi2_dist.transport.secure failed)"
mv router/acl.json5.new router/acl.json5

for d in "${ROLE_DIRS[@]}"; do
    PI2_CERTS_PATH="${INSTALL%/}/$d" bash "$HERE/install-configs.sh" "$d" >/dev/null
done

chmod 700 . "${ROLE_DIRS[@]}"
[[ -d workers ]] && chmod 700 workers
for d in "${ROLE_DIRS[@]}"; do
    chmod 600 "$d"/*.key "$d/password" "$d"/*.json5
    chmod 644 "$d"/*.pem "$d/user"
done
chmod 600 ca.key router/users.txt
chmod 644 ca.pem
echo "make-certs: $(pwd): router, learner, status, workers: ${WORKERS[*]:-none}${REVOKE[*]:+ (revoked: ${REVOKE[*]})}; configs name $INSTALL/"
