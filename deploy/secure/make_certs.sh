#!/usr/bin/env bash
# Test credentials for the hardened deployment: one CA, a router certificate, and per identity a client
# certificate (its common name is the identity the access-control policy matches) and a random password,
# plus the router's user/password dictionary. Everything lands in one directory that is never committed.
#
#   deploy/secure/make_certs.sh [--out DIR] [--router-address ADDR]... [--identity NAME]...
#
# Defaults: --out deploy/secure/secrets, router addresses 127.0.0.1 and localhost, identities
# gateway estimator controller reporter supervisor planner operator. Existing files in DIR are replaced.
set -euo pipefail

out="$(dirname "$0")/secrets"
addresses=()
identities=()
while [[ $# -gt 0 ]]; do
    case "$1" in
        --out) out="$2"; shift 2 ;;
        --router-address) addresses+=("$2"); shift 2 ;;
        --identity) identities+=("$2"); shift 2 ;;
        -h|--help) sed -n '2,9p' "$0"; exit 0 ;;
        *) echo "make_certs.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
done
[[ ${#addresses[@]} -gt 0 ]] || addresses=(127.0.0.1 localhost)
[[ ${#identities[@]} -gt 0 ]] || identities=(gateway estimator controller reporter supervisor planner operator)
for name in "${identities[@]}"; do
    # The identity is a user name in the dictionary (user:password lines) and a file name: keep it plain.
    [[ "$name" =~ ^[A-Za-z0-9_-]{1,64}$ ]] || { echo "make_certs.sh: identity '$name' must be 1-64 of [A-Za-z0-9_-]" >&2; exit 2; }
done

mkdir -p "$out"
chmod 700 "$out"
umask 077
days=30  # test credentials: short-lived on purpose

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

key "$out/ca.key"
openssl req -x509 -new -key "$out/ca.key" -days "$days" -subj "/CN=armscale test CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem"

# issue NAME SUBJECT_ALT_NAMES EXTENDED_KEY_USAGE: a CA-signed leaf certificate NAME.pem with key NAME.key.
issue() {
    local name="$1" san="$2" usage="$3" ext
    key "$out/$name.key"
    openssl req -new -key "$out/$name.key" -subj "/CN=$name" -out "$out/$name.csr"
    ext="$(mktemp)"
    {
        echo "basicConstraints=critical,CA:FALSE"
        echo "keyUsage=critical,digitalSignature"
        echo "extendedKeyUsage=$usage"
        [[ -z "$san" ]] || echo "subjectAltName=$san"
    } >"$ext"
    openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
        -days "$days" -extfile "$ext" -out "$out/$name.pem" 2>/dev/null
    rm -f "$ext" "$out/$name.csr"
}

router_san=""
for address in "${addresses[@]}"; do
    if [[ "$address" =~ ^[0-9.]+$ || "$address" == *:* ]]; then entry="IP:$address"; else entry="DNS:$address"; fi
    router_san="${router_san:+$router_san,}$entry"
done
issue router "$router_san" serverAuth

: >"$out/usrpwd.txt"
for name in "${identities[@]}"; do
    issue "$name" "" clientAuth
    password="$(openssl rand -hex 24)"
    printf '%s' "$password" >"$out/$name.password"
    printf '%s:%s\n' "$name" "$password" >>"$out/usrpwd.txt"
done
rm -f "$out/ca.srl"
echo "credentials for router and ${identities[*]} in $out (valid $days days)"
