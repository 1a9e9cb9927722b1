#!/usr/bin/env sh
# Generate the fleet's TLS material and credentials into docker/secrets/ (git-ignored):
#   secrets/tls/ca.pem, ca-key.pem     a private CA (keep ca-key.pem offline once done)
#   secrets/tls/router.pem, router-key.pem   the router's certificate for the names below
#   secrets/credentials.txt            user:password lines for zenohd (random passwords)
#   secrets/server.json5, agent.json5  docker/zenoh/{server,agent}.json5 with those passwords
# Usage: docker/make-certs.sh [extra DNS name or IP of the router host ...]
# STEERLAB_SECRETS_DIR overrides the output folder.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
out="${STEERLAB_SECRETS_DIR:-$here/secrets}"
mkdir -p "$out/tls"
umask 077
cd "$out/tls"

san="DNS:zenohd,DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
  case "$name" in
    *[!0-9.]*) san="$san,DNS:$name" ;;
    *) san="$san,IP:$name" ;;
  esac
done

if [ ! -f ca.pem ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 3650 \
    -subj "/CN=steerlab fleet CA" -keyout ca-key.pem -out ca.pem \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign"
fi
openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=zenohd" \
  -keyout router-key.pem -out router.csr
printf 'subjectAltName=%s\nbasicConstraints=critical,CA:FALSE\nextendedKeyUsage=serverAuth\n' "$san" > router.ext
openssl x509 -req -in router.csr -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days 825 \
  -extfile router.ext -out router.pem
rm -f router.csr router.ext
chmod 644 ca.pem router.pem
# zenohd in its container reads the key as another user.
chmod 644 router-key.pem

cd "$out"
if [ ! -f credentials.txt ]; then
  server_pw=$(openssl rand -hex 16)
  agent_pw=$(openssl rand -hex 16)
  printf 'steerlab-server:%s\nsteerlab-agent:%s\n' "$server_pw" "$agent_pw" > credentials.txt
  sed "s/CHANGE-ME-server/$server_pw/" "$here/zenoh/server.json5" > server.json5
  sed "s/CHANGE-ME-agent/$agent_pw/" "$here/zenoh/agent.json5" > agent.json5
fi
# The containers run as an unprivileged user that must read these; the CA key stays private.
chmod 644 credentials.txt server.json5 agent.json5
echo "wrote $out (router names: $san)"
