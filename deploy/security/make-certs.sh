#!/usr/bin/env bash
# Creates a test certificate authority and one key + certificate per identity, for Zenoh's TLS
# with mutual authentication (deploy/zenoh/*.json5). The certificate's common name is the
# identity the learner host's access control knows (`learner`, `vision`, `operator`, `viz`,
# `agent-a0`, …). Only the router's certificate (`--router`, default `learner`: the learner host)
# may serve: it alone carries `serverAuth` and the names `localhost`, 127.0.0.1 and the addresses
# given with --ip (so that clients can verify the router's name). Every other certificate is for
# clients only (`clientAuth`, its identity as its one name), so a compromised robot host cannot
# pose as the router with its own certificate.
#
#   deploy/security/make-certs.sh OUT_DIR [--ip 10.0.0.2 ...] [--router learner] [--days 365] [IDENTITY ...]
#
# Default identities: learner vision operator viz agent-a0 agent-a1 agent-a2 agent-a3.
# Writes OUT_DIR/ca.pem (give it to every host), OUT_DIR/<identity>.pem, <identity>-key.pem and
# <identity>.password (give each host only its own), and OUT_DIR/users.txt, the `user:password`
# dictionary of the router (the learner host). The CA's key (ca-key.pem) signs new identities;
# keep it off the robots. Test certificates: for production use your organisation's CA.
set -euo pipefail

out=""
ips=()
days=365
ids=()
router=learner
while (($#)); do
  case "$1" in
    --ip) ips+=("$2"); shift 2 ;;
    --router) router="$2"; shift 2 ;;
    --days) days="$2"; shift 2 ;;
    -h|--help) sed -n '2,19p' "$0"; exit 0 ;;
    -*) echo "make-certs.sh: unknown option $1" >&2; exit 2 ;;
    *) if [[ -z "$out" ]]; then out="$1"; else ids+=("$1"); fi; shift ;;
  esac
done
[[ -n "$out" ]] || { echo "usage: make-certs.sh OUT_DIR [--ip ADDR ...] [--days N] [IDENTITY ...]" >&2; exit 2; }
((${#ids[@]})) || ids=(learner vision operator viz agent-a0 agent-a1 agent-a2 agent-a3)
for id in "${ids[@]}"; do
  [[ "$id" =~ ^[A-Za-z0-9._-]+$ ]] || { echo "make-certs.sh: identity '$id' must be letters, digits, . _ -" >&2; exit 2; }
done
command -v openssl >/dev/null || { echo "make-certs.sh: needs openssl (apt-get install openssl)" >&2; exit 1; }
mkdir -p "$out"
umask 077

if [[ ! -f "$out/ca.pem" ]]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days "$days" \
    -subj "/CN=kgrl test CA" -keyout "$out/ca-key.pem" -out "$out/ca.pem" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
fi

san="DNS:localhost,IP:127.0.0.1"
for ip in "${ips[@]}"; do san+=",IP:$ip"; done
for id in "${ids[@]}"; do
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$id" \
    -keyout "$out/$id-key.pem" -out "$out/$id.csr" 2>/dev/null
  ext="$out/$id.ext"
  if [[ "$id" == "$router" ]]; then
    printf 'subjectAltName=DNS:%s,%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n' "$id" "$san" >"$ext"
  else
    printf 'subjectAltName=DNS:%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=clientAuth\n' "$id" >"$ext"
  fi
  openssl x509 -req -in "$out/$id.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" -CAcreateserial \
    -days "$days" -extfile "$ext" -out "$out/$id.pem" 2>/dev/null
  rm -f "$out/$id.csr" "$ext"
  [[ -f "$out/$id.password" ]] || openssl rand -hex 16 >"$out/$id.password"
done
: >"$out/users.txt"
for f in "$out"/*.password; do
  printf '%s:%s\n' "$(basename "$f" .password)" "$(head -n1 "$f")" >>"$out/users.txt"
done
chmod 644 "$out"/*.pem
chmod 600 "$out"/*-key.pem "$out"/*.password "$out/users.txt"
echo "certificates for ${ids[*]} in $out (CA: $out/ca.pem)"
