#!/usr/bin/env bash
# Lab certificate authority and per-service identities for mutual TLS on the
# DecompGrind bus (docs/security.md).
#
#   deploy/make-certs.sh OUTDIR [--days N] [--new-ca | --retire-old-cas] [NAME[=SAN,SAN...]]...
#
# NAME is an identity: the certificate's common name, which the router's
# access control (deploy/zenoh/tls/router.json5) matches. Without names the
# lab set is made: one identity per service, named after it. Every identity
# carries the SANs DNS:NAME, DNS:localhost and IP:127.0.0.1, plus the host's
# SANs: for the default set DECOMPGRIND_SANS_ARMS / _GPU / _OPS (for example
# "DNS:arms.lab,IP:192.168.10.2"; default DNS:arms, DNS:gpu, DNS:ops), for a
# named identity the SANs after "=". Clients check the router's name when
# they connect, so the router's SANs must cover the address in their
# zenoh.connect.
#
# Output, all PEM:
#   OUTDIR/ca.pem           trust bundle: every lab CA still valid (give to every host)
#   OUTDIR/NAME.pem/.key    identity certificate and private key (give to its host only)
#   OUTDIR/ca/              the CAs' private keys: keep them off the lab hosts
#
# Idempotent: an existing CA is reused; an identity is (re)issued only when it
# is missing, not signed by the current CA, has other SANs than asked for, or
# expires within 30 days. --new-ca starts a new current CA (rotation): the old
# one stays in ca.pem until it expires, so hosts with old and new identities
# keep talking while units are restarted one by one. --retire-old-cas ends
# a rotation: it drops every CA but the current one from ca.pem (their files
# move to ca/retired/), and refuses while an identity in OUTDIR still needs one.
set -euo pipefail

usage() { echo "usage: $0 OUTDIR [--days N] [--new-ca | --retire-old-cas] [NAME[=SAN,SAN...]]..." >&2; exit 2; }
[ $# -ge 1 ] || usage
out="$1"; shift
days=825          # identity validity (about 27 months)
ca_days=3650      # CA validity: long, so rotations overlap comfortably
renew_within=$((30 * 24 * 3600))
new_ca=0
retire=0
names=()
while [ $# -gt 0 ]; do
  case "$1" in
    --days) [ $# -ge 2 ] || usage; days="$2"; shift 2 ;;
    --new-ca) new_ca=1; shift ;;
    --retire-old-cas) retire=1; shift ;;
    -h|--help) usage ;;
    -*) echo "$0: unknown option $1" >&2; usage ;;
    *) names+=("$1"); shift ;;
  esac
done
[ "$new_ca" = 1 ] && [ "$retire" = 1 ] && { echo "$0: --new-ca and --retire-old-cas do not go together" >&2; exit 2; }
[[ "$days" =~ ^[0-9]+$ ]] && [ "$days" -ge 1 ] || { echo "$0: --days must be a positive integer" >&2; exit 2; }
command -v openssl >/dev/null || { echo "$0: openssl is not installed (apt-get install openssl)" >&2; exit 1; }

if [ ${#names[@]} -eq 0 ]; then
  # The services of shared/graph.toml and the host each runs on (docs/deploy.md).
  arms="${DECOMPGRIND_SANS_ARMS:-DNS:arms}"
  gpu="${DECOMPGRIND_SANS_GPU:-DNS:gpu}"
  ops="${DECOMPGRIND_SANS_OPS:-DNS:ops}"
  names=("router=$arms" "simhw=$arms" "controller=$arms" "lcfa=$gpu" "gcsp=$gpu"
         "vision=$ops" "sequencer=$ops" "recorder=$ops")
fi

umask 077
mkdir -p "$out/ca"
cadir="$out/ca"

new_key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1"; }
same_key() { [ "$(openssl x509 -in "$1" -noout -pubkey)" = "$(openssl pkey -in "$2" -pubout)" ]; }

# --- the current CA ---------------------------------------------------------
if [ "$new_ca" = 1 ] || [ ! -s "$cadir/current.pem" ]; then
  stamp="$(date -u +%Y%m%dT%H%M%SZ)"
  n=1; base="$stamp"
  while [ -e "$cadir/ca-$stamp.pem" ]; do n=$((n + 1)); stamp="$base-$n"; done
  new_key "$cadir/ca-$stamp.key"
  openssl req -x509 -new -sha256 -days "$ca_days" -key "$cadir/ca-$stamp.key" \
    -subj "/O=DecompGrind lab/CN=DecompGrind lab CA $stamp" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -addext "subjectKeyIdentifier=hash" \
    -out "$cadir/ca-$stamp.pem"
  ln -sfn "ca-$stamp.pem" "$cadir/current.pem"
  ln -sfn "ca-$stamp.key" "$cadir/current.key"
  echo "make-certs: new CA $cadir/ca-$stamp.pem" >&2
fi

# --- identities ----------------------------------------------------------------
issued=0
for spec in "${names[@]}"; do
  name="${spec%%=*}"
  extra=""
  [ "$spec" != "$name" ] && extra="${spec#*=}"
  if ! [[ "$name" =~ ^[A-Za-z0-9][A-Za-z0-9._-]*$ ]]; then
    echo "$0: bad identity name '$name' (letters, digits, . _ -)" >&2; exit 2
  fi
  sans="DNS:$name,DNS:localhost,IP:127.0.0.1${extra:+,$extra}"
  cert="$out/$name.pem"; key="$out/$name.key"; sanfile="$cadir/$name.sans"
  if [ -s "$cert" ] && [ -s "$key" ] && [ "$(cat "$sanfile" 2>/dev/null)" = "$sans" ] \
     && openssl verify -CAfile "$cadir/current.pem" "$cert" >/dev/null 2>&1 \
     && openssl x509 -in "$cert" -noout -checkend "$renew_within" >/dev/null && same_key "$cert" "$key"; then
    continue
  fi
  new_key "$key.new"
  csr="$(mktemp)"; ext="$(mktemp)"
  openssl req -new -sha256 -key "$key.new" -subj "/O=DecompGrind lab/CN=$name" -out "$csr"
  cat > "$ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyAgreement
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$sans
subjectKeyIdentifier=hash
authorityKeyIdentifier=keyid
EOF
  if ! openssl x509 -req -sha256 -days "$days" -in "$csr" -CA "$cadir/current.pem" -CAkey "$cadir/current.key" \
       -CAcreateserial -CAserial "$cadir/serial" -extfile "$ext" -out "$cert.new" 2>"$ext.err"; then
    cat "$ext.err" >&2; rm -f "$csr" "$ext" "$ext.err" "$key.new" "$cert.new"
    echo "$0: could not issue $name (bad SAN list '$extra'?)" >&2; exit 1
  fi
  rm -f "$csr" "$ext" "$ext.err"
  chmod 600 "$key.new"; chmod 644 "$cert.new"
  mv -f "$key.new" "$key"; mv -f "$cert.new" "$cert"
  echo "$sans" > "$sanfile"
  issued=$((issued + 1))
  echo "make-certs: issued $name ($sans)" >&2
done

# --- retiring the CAs before the current one ----------------------------------
if [ "$retire" = 1 ]; then
  stale=()
  for cert in "$out"/*.pem; do
    [ "$(basename "$cert")" = ca.pem ] && continue
    openssl verify -CAfile "$cadir/current.pem" "$cert" >/dev/null 2>&1 || stale+=("$(basename "$cert" .pem)")
  done
  if [ ${#stale[@]} -gt 0 ]; then
    echo "$0: not retiring: ${stale[*]} not signed by the current CA yet (re-run without --retire-old-cas first)" >&2
    exit 1
  fi
  current="$(readlink "$cadir/current.pem")"
  mkdir -p "$cadir/retired"
  for ca in "$cadir"/ca-*.pem; do
    [ "$(basename "$ca")" = "$current" ] && continue
    mv -f "$ca" "${ca%.pem}.key" "$cadir/retired/" 2>/dev/null || true
    echo "make-certs: retired $(basename "$ca")" >&2
  done
fi

# --- the trust bundle: every CA that has not expired ------------------------
bundle="$(mktemp "$out/.ca.pem.XXXXXX")"
for ca in "$cadir"/ca-*.pem; do
  if openssl x509 -in "$ca" -noout -checkend 0 >/dev/null; then
    cat "$ca" >> "$bundle"
  fi
done
chmod 644 "$bundle"
mv -f "$bundle" "$out/ca.pem"

echo "make-certs: $out: ${#names[@]} identities, $issued issued now" >&2
