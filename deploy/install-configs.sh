#!/usr/bin/env bash
# Fill a secured Zenoh config template (deploy/zenoh/ROLE-secure.json5) for one role directory.
#
# Usage: deploy/install-configs.sh ROLEDIR [OUTDIR]
#   ROLEDIR  one role directory made by deploy/make-certs.sh (DIR/router, DIR/learner, DIR/status
#            or DIR/workers/ID) or a copy of it; its role is the certificate it holds (router.pem,
#            learner.pem, status.pem or worker.pem), its user and password are in its user and password files,
#            the router's access control in its acl.json5
#   OUTDIR   where ROLE.json5 is written, mode 600 (default ROLEDIR)
# The config names the files by ROLEDIR's absolute path, or by PI2_CERTS_PATH if set (the path the
# files will have on the target, e.g. /etc/pi2/workers/w1 inside a container). make-certs.sh runs
# this for every role directory it writes.
set -euo pipefail
export LC_ALL=C

die() { echo "install-configs: $*" >&2; exit 2; }
[[ $# -ge 1 && $# -le 2 && "$1" != -h && "$1" != --help ]] || { sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
HERE="$(cd "$(dirname "$0")" && pwd)"
[[ -d "$1" ]] || die "$1 is not a directory"
SRC="$(cd "$1" && pwd)"
OUT="${2:-$SRC}"
if [[ -d "$SRC/router" && -d "$SRC/learner" ]]; then
    die "$SRC holds every role: give one role directory ($SRC/router, $SRC/learner, $SRC/status or $SRC/workers/ID)"
fi
roles=()
for r in router learner status worker; do [[ ! -f "$SRC/$r.pem" ]] || roles+=("$r"); done
[[ ${#roles[@]} -eq 1 ]] || die "$SRC must hold exactly one of router.pem, learner.pem, status.pem, worker.pem (a make-certs.sh role directory)"
role="${roles[0]}"
for f in ca.pem "$role.pem" "$role.key" user password; do
    [[ -f "$SRC/$f" ]] || die "$SRC/$f missing"
done
user="$(cat "$SRC/user")"
password="$(cat "$SRC/password")"
case "$role" in
    router|learner|status) [[ "$user" == "pi2-$role" ]] || die "$SRC/user is '$user', want pi2-$role" ;;
    worker) [[ "$user" =~ ^pi2-worker-[A-Za-z0-9_.-]{1,64}$ ]] || die "$SRC/user '$user' is not pi2-worker-ID" ;;
esac
# passwords from make-certs.sh are hex; refuse anything that would break the JSON5 string or sed
[[ "$password" =~ ^[A-Za-z0-9._~+-]+$ ]] || die "$SRC/password has characters other than [A-Za-z0-9._~+-]"
CERTS="${PI2_CERTS_PATH:-$SRC}"
[[ "$CERTS" == /* && "$CERTS" != *[\"\\\|\&]* && "$CERTS" != *$'\n'* ]] ||
    die "certificate path '$CERTS' must be absolute, without \" \\ | & or newlines"

mkdir -p "$OUT"
umask 077
tmp="$(mktemp "$OUT/.$role.json5.XXXXXX")"
trap 'rm -f "$tmp"' EXIT
tpl="$HERE/zenoh/$role-secure.json5"
acl=""
if [[ "$role" == router ]]; then
    # the access control of the issued workers replaces the template's section between the markers
    acl="$SRC/acl.json5"
    [[ -s "$acl" && "$(head -c1 "$acl")" == "{" ]] || die "$acl missing or not a JSON object"
    grep -qE '^[[:space:]]*// @ACL-BEGIN@' "$tpl" && grep -qE '^[[:space:]]*// @ACL-END@' "$tpl" ||
        die "$tpl lacks the // @ACL-BEGIN@ and // @ACL-END@ marker lines"
fi
# the values reach awk through its environment, never a command line (the password is a secret);
# none holds & or \ (checked above), which gsub would treat specially
PI2_FILL_CERTS="$CERTS" PI2_FILL_USER="$user" PI2_FILL_PASSWORD="$password" awk -v acl="$acl" '
    BEGIN { if (acl != "") { while ((getline line < acl) > 0) text = text (text == "" ? "" : "\n") line; close(acl) } }
    acl != "" && /^[ \t]*\/\/ @ACL-BEGIN@/ { print; print "  access_control: " text ","; skip = 1; next }
    acl != "" && /^[ \t]*\/\/ @ACL-END@/ { skip = 0 }
    skip { next }
    {
        gsub(/@CERTS@/, ENVIRON["PI2_FILL_CERTS"])
        gsub(/@USER@/, ENVIRON["PI2_FILL_USER"])
        gsub(/@PASSWORD@/, ENVIRON["PI2_FILL_PASSWORD"])
        print
    }' "$tpl" >"$tmp"
chmod 600 "$tmp"
mv "$tmp" "$OUT/$role.json5"
trap - EXIT
echo "install-configs: wrote $OUT/$role.json5 ($user, files in $CERTS)"
