# steerlab fleet: a Zenoh router with TLS + user/password + ACL, the server, a simulated agent.
#
#   docker/make-certs.sh            # once: CA, router certificate, random credentials (docker/secrets/)
#   docker compose up -d            # zenohd + server + agent-sim; UI at http://127.0.0.1:8000
#   docker compose --profile robot up -d agent-robot   # on the robot itself (see docs/real_robot.md)
#
# Security is described in docs/zenoh_security.md. The web UI is published on loopback only.

x-agent: &agent
  build:
    context: .
    dockerfile: docker/agent.Dockerfile
  image: steerlab/agent:latest
  restart: unless-stopped
  environment:
    PYTHONUNBUFFERED: "1"

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    restart: unless-stopped
    ports:
      - "7447:7447"           # TLS only (see docker/zenoh/router.json5): robots connect here
    volumes:
      - ./docker/secrets/router.json5:/etc/zenoh/router.json5:ro
      - ./docker/secrets/tls:/etc/zenoh/tls:ro
      - ./docker/secrets/credentials.txt:/etc/zenoh/credentials.txt:ro
    healthcheck:
      test: ["CMD", "nc", "-z", "127.0.0.1", "7447"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 5s

  server:
    build:
      context: .
      dockerfile: docker/server.Dockerfile
    image: steerlab/server:latest
    restart: unless-stopped
    command: ["steerlab", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data",
              "--zenoh-config", "/etc/zenoh/server.json5"]
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - steerlab-data:/data
      - ./docker/secrets/server.json5:/etc/zenoh/server.json5:ro
      - ./docker/secrets/tls/ca.pem:/etc/zenoh/tls/ca.pem:ro
    depends_on:
      zenohd:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=4).status != 200)"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 30s

  agent-sim:
    <<: *agent
    command: ["steerlab", "agent", "--robot-id", "sim1", "--sim", "--world", "office",
              "--zenoh-config", "/etc/zenoh/agent.json5"]
    volumes:
      - ./docker/secrets/agent-sim1.json5:/etc/zenoh/agent.json5:ro
      - ./docker/secrets/tls/ca.pem:/etc/zenoh/tls/ca.pem:ro
    depends_on:
      zenohd:
        condition: service_healthy
    healthcheck: &agent-health
      test: ["CMD", "python", "/app/docker/healthcheck_agent.py", "--robot-id", "sim1",
             "--zenoh-config", "/etc/zenoh/agent.json5"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 30s

  # The real robot (Jetson + D415 + Arduino). Runs on the robot, which reaches the router
  # over Wi-Fi: STEERLAB_ROUTER_IP is the address of the host running zenohd (its name
  # "zenohd" is in the router certificate, so TLS verification holds).
  agent-robot:
    <<: *agent
    profiles: ["robot"]
    user: root                  # raw USB (RealSense, RSUSB backend) and the serial port
    command: ["steerlab", "agent", "--robot-id", "${ROBOT_ID:-robot1}",
              "--camera", "realsense", "--drive", "serial", "--drive-opt", "port=/dev/arduino",
              "--zenoh-config", "/etc/zenoh/agent.json5"]
    extra_hosts:
      - "zenohd:${STEERLAB_ROUTER_IP:-127.0.0.1}"
    devices:
      - "${ARDUINO_DEVICE:-/dev/ttyACM0}:/dev/arduino"
    volumes:
      - /dev/bus/usb:/dev/bus/usb     # the camera, also after a replug (new device number)
      - ./docker/secrets/agent-${ROBOT_ID:-robot1}.json5:/etc/zenoh/agent.json5:ro
      - ./docker/secrets/tls/ca.pem:/etc/zenoh/tls/ca.pem:ro
    device_cgroup_rules:
      - "c 189:* rmw"                 # USB character devices, present now or plugged later
    healthcheck:
      <<: *agent-health
      test: ["CMD", "python", "/app/docker/healthcheck_agent.py", "--robot-id", "${ROBOT_ID:-robot1}",
             "--zenoh-config", "/etc/zenoh/agent.json5"]

volumes:
  steerlab-data:
