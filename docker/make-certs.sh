#!/usr/bin/env sh
# Generate the fleet's TLS material and credentials into docker/secrets/ (git-ignored):
#   secrets/tls/ca.pem, ca-key.pem     a private CA (keep ca-key.pem offline once done)
#   secrets/tls/router.pem, router-key.pem   the router's certificate for the names below
#   secrets/credentials.txt            user:password lines for zenohd (random passwords):
#                                      steerlab-server, and robot-<id> for each robot
#   secrets/router.json5               docker/zenoh/router.json5 with per-robot ACL rules
#   secrets/server.json5               docker/zenoh/server.json5 with its password
#   secrets/agent-<id>.json5           docker/zenoh/agent.json5 for robot <id> (its own user)
# Usage: STEERLAB_ROBOTS="sim1 bot2" docker/make-certs.sh [extra DNS name or IP of the router host ...]
# STEERLAB_ROBOTS (default "sim1") lists the fleet; rerun with more ids to add robots
# (existing passwords are kept). STEERLAB_SECRETS_DIR overrides the output folder.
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
# Per-robot users and ACL (docker/fleet_acl.py needs only the Python standard library).
python3 "$here/fleet_acl.py" "$out" ${STEERLAB_ROBOTS:-sim1}
# The containers run as an unprivileged user that must read these; the CA key stays private.
chmod 644 credentials.txt router.json5 server.json5 agent-*.json5
echo "wrote $out (router names: $san)"
