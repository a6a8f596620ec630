# Virtual IEHA on the host's SocketCAN: one emulator (virtual joints) and one joint controller.
#
#   sudo scripts/setup-vcan.sh                        # once per boot, on the host: vcan0 up
#   mkdir -p out                                      # yours, before Docker creates it as root
#   export IEHA_UID=$(id -u) IEHA_GID=$(id -g)        # the containers run as you, so they can write ./out
#   docker compose -f docker/compose.yaml up --build  # emulator + controller; Ctrl-C stops both
#   docker compose -f docker/compose.yaml run --rm controller ieha-ctl --help
#
# network_mode: host puts the containers in the host's network namespace, where vcan0 (or a real can0 of a
# USB-CAN adapter: set IEHA_CHANNEL=can0) lives. Results (metrics, traces) land in ./out on the host.
# Without IEHA_UID the image's own user (uid 10001) runs, which can write ./out only if it owns it
# (sudo chown 10001 out). HOME and the numba/matplotlib caches are in /tmp: writable for any uid.
name: virtual-ieha

x-ieha: &ieha
  image: virtual-ieha:latest
  network_mode: host
  user: "${IEHA_UID:-10001}:${IEHA_GID:-10001}"
  volumes:
    - ../out:/data/out
  environment:
    CAN_INTERFACE: socketcan
    CAN_CHANNEL: ${IEHA_CHANNEL:-vcan0}
    HOME: /tmp
    NUMBA_CACHE_DIR: /tmp/numba-cache
    MPLCONFIGDIR: /tmp/matplotlib

services:
  emulator:
    <<: *ieha
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["ieha-emu", "run", "--nodes", "1", "--mode", "realtime", "--metrics", "out/emulator-metrics.json"]
    restart: unless-stopped
    stop_signal: SIGINT

  controller:
    <<: *ieha
    depends_on:
      - emulator
    # a 5 mm, 0.5 Hz sine for 10 s; the trace lands in ./out for ieha-ctl jitter/plot/verify
    command: ["ieha-ctl", "track", "--nodes", "1", "--trajectory", "sine:0.005:0.5", "--duration", "10",
              "--timeout", "30", "--log", "out/controller.blf"]
