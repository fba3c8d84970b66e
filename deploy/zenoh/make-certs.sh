#!/usr/bin/env bash
# Make the swarm's CA and one certificate per member for Zenoh's mutual TLS.
#
#   deploy/zenoh/make-certs.sh DIR NAME[:DNS,...] ...
#   deploy/zenoh/make-certs.sh keys uav-1 uav-2 uav-3 gcs router:ground.local
#
# In DIR: ca.pem and ca.key (the CA: made once, kept if there; keep ca.key off the aircraft),
# then for each NAME: NAME.pem (CN=NAME, signed by the CA) and NAME.key (its private key,
# mode 0600). The common name is the member's identity in the access control: uav-N for UAV N,
# gcs for the ground station, router for a zenohd. Names after a colon are added to the
# certificate as DNS names (a router's, which clients check); 127.0.0.1 is always one of its
# addresses. A NAME whose files exist is kept, not re-issued: delete its two files to renew it.
# Needs openssl (Debian package openssl). Each file appears whole or not at all.
set -euo pipefail

usage() { echo "usage: $0 DIR NAME[:DNS,...] ..." >&2; exit 2; }
[ $# -ge 2 ] || usage
dir=$1; shift
command -v openssl >/dev/null || { echo "$0: openssl not found (apt install openssl)" >&2; exit 1; }
mkdir -p "$dir"
umask 077
tmp=$(mktemp -d "$dir/.make-certs.XXXXXX")
trap 'rm -rf "$tmp"' EXIT

for spec in "$@"; do
  name=${spec%%:*}
  if ! [[ $name =~ ^(uav-[1-9][0-9]{0,4}|gcs|router)$ ]]; then
    echo "$0: $name: a name is uav-N, gcs or router" >&2; exit 2
  fi
done

if [ ! -f "$dir/ca.pem" ] || [ ! -f "$dir/ca.key" ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 3650 \
    -subj "/CN=swarm-ca" -keyout "$tmp/ca.key" -out "$tmp/ca.pem" 2>/dev/null
  mv "$tmp/ca.key" "$dir/ca.key"
  chmod 644 "$tmp/ca.pem"
  mv "$tmp/ca.pem" "$dir/ca.pem"
  echo "made the CA: $dir/ca.pem (keep $dir/ca.key off the aircraft)"
fi

for spec in "$@"; do
  name=${spec%%:*}
  extra=""
  [ "$spec" != "$name" ] && extra=${spec#*:}
  if [ -f "$dir/$name.pem" ] && [ -f "$dir/$name.key" ]; then
    echo "kept $dir/$name.pem"; continue
  fi
  san="DNS:$name,IP:127.0.0.1"
  IFS=',' read -ra dns <<< "$extra"
  for d in "${dns[@]}"; do [ -n "$d" ] && san="$san,DNS:$d"; done
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -subj "/CN=$name" -keyout "$tmp/$name.key" -out "$tmp/$name.csr" 2>/dev/null
  printf "subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\n" "$san" > "$tmp/$name.ext"
  openssl x509 -req -in "$tmp/$name.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" \
    -CAcreateserial -CAserial "$tmp/ca.srl" -days 825 -extfile "$tmp/$name.ext" \
    -out "$tmp/$name.pem" 2>/dev/null
  chmod 644 "$tmp/$name.pem"
  mv "$tmp/$name.key" "$dir/$name.key"
  mv "$tmp/$name.pem" "$dir/$name.pem"
  echo "made $dir/$name.pem ($san)"
done
