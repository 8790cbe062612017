#!/usr/bin/env bash
# Fill the secured Zenoh config templates (deploy/zenoh/*-secure.json5) for one machine.
#
# Usage: deploy/install-configs.sh CERTDIR OUTDIR [ROLE ...]
#   CERTDIR  a directory made by deploy/make-certs.sh (its passwords.env gives the passwords), or
#            one holding a copy of the files this machine needs (then pass the passwords in the
#            environment: PI2_ROUTER_PASSWORD, PI2_LEARNER_PASSWORD, PI2_WORKER_PASSWORD)
#   OUTDIR   where router.json5 / learner.json5 / worker.json5 are written (mode 600)
#   ROLE     router, learner, worker (default: all three)
# The configs name the certificate files by CERTDIR's absolute path, or by PI2_CERTS_PATH if set
# (the path where the files will be on the target, e.g. /etc/pi2/certs inside a container).
set -euo pipefail
[[ $# -ge 2 ]] || { sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
HERE="$(cd "$(dirname "$0")" && pwd)"
CERTS="$(cd "$1" && pwd)"; OUT="$2"; shift 2
ROLES=("$@"); [[ ${#ROLES[@]} -gt 0 ]] || ROLES=(router learner worker)
if [[ -f "$CERTS/passwords.env" ]]; then
    # shellcheck disable=SC1091
    set -a; source "$CERTS/passwords.env"; set +a
fi
mkdir -p "$OUT"
umask 077
for role in "${ROLES[@]}"; do
    case "$role" in router|learner|worker) ;; *) echo "install-configs: unknown role '$role'" >&2; exit 2 ;; esac
    var="PI2_${role^^}_PASSWORD"
    [[ -n "${!var:-}" ]] || { echo "install-configs: $var is not set (no $CERTS/passwords.env?)" >&2; exit 2; }
    for f in ca.pem "$role.pem" "$role.key"; do
        [[ -f "$CERTS/$f" ]] || { echo "install-configs: $CERTS/$f missing" >&2; exit 2; }
    done
    [[ "$role" != router || -f "$CERTS/users.txt" ]] || { echo "install-configs: $CERTS/users.txt missing" >&2; exit 2; }
    # passwords from make-certs.sh are hex; refuse anything that would break the JSON5 string or sed
    [[ "${!var}" =~ ^[A-Za-z0-9._~+-]+$ ]] || { echo "install-configs: $var has characters other than [A-Za-z0-9._~+-]" >&2; exit 2; }
    sed -e "s|@CERTS@|${PI2_CERTS_PATH:-$CERTS}|g" -e "s|@$var@|${!var}|g" "$HERE/zenoh/$role-secure.json5" >"$OUT/$role.json5"
    echo "install-configs: wrote $OUT/$role.json5"
done
