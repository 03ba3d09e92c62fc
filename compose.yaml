# BRIS deployment: one service per container, three profiles (deploy/README.md, step by step).
#
#   docker compose --profile jetson up -d        the Jetson: Zenoh router, drivers, supervisor ...
#   docker compose --profile workstation up -d   the GPU workstation: perception, console
#   docker compose --profile sim up              everything on one machine around the simulator
#   docker compose --profile synthetic up        stand-in sensor publishers, no physics
#
# Two hosts (jetson, workstation): every service is a client of the router on the Jetson
# over mutual TLS; the router's access control (deploy/zenoh/jetson-router.json5) lets each
# identity put only its own keys. Each container mounts its identity's certificate folder
# (deploy/certs/out/<identity>, made by deploy/certs/make-test-certs.sh or issued by your
# CA) at /etc/bris/tls, its host's Zenoh client config at /etc/bris/zenoh/client.json5, and
# reads its host's env file from deploy/config/.
#
# Restart policy (a safety choice, deploy/README.md "Restarts"): nothing that can move the
# rig, or decide that it may move, restarts by itself (restart: "no"): a crashed driver,
# the supervisor, teleop, the joystick, the MPC, perception, the cameras and the router stay
# down until an operator restarts them deliberately; meanwhile the drivers hold their safe
# states (command deadlines) and the supervisor, missing a service, approves nothing that
# needs it. A driver that does start is torque-off / stopped until an approved command
# arrives, and the supervisor approves only once every expected service is present.
# Only the recorder (the audit trail) and the console (the screen and its e-stop button)
# restart on failure: they command nothing without a fresh, authenticated operator action.
#
# Healthchecks: deploy/tools/netcheck.py health --service NAME, inside the container, with
# its identity: healthy while the service's own 1 Hz health message arrives in a live state.

x-bris-build-cpu: &build-cpu
  context: .
  dockerfile: deploy/images/cpu.Dockerfile

x-bris-health: &health
  interval: 30s
  timeout: 8s
  retries: 3
  start_period: 60s

# --- the Jetson: control node, Zenoh router ----------------------------------------------------
x-jetson: &jetson
  profiles: [jetson]
  image: bris/jetson:dev
  build:
    context: .
    dockerfile: deploy/images/jetson.Dockerfile
  # Host networking: the router listens on the Jetson's own address for the workstation,
  # the arm is on the rig's Ethernet, and services reach the router on 127.0.0.1.
  network_mode: host
  env_file: deploy/config/jetson.env
  restart: "no"
  depends_on:
    router:
      condition: service_started
  stop_signal: SIGTERM
  stop_grace_period: 10s

# --- the GPU workstation: perception, console ---------------------------------------------------
x-workstation: &workstation
  profiles: [workstation]
  image: bris/workstation:dev
  build:
    context: .
    dockerfile: deploy/images/workstation.Dockerfile
  env_file: deploy/config/workstation.env
  # The router's certificate names bris-jetson; point it at the Jetson's address.
  extra_hosts:
    - "bris-jetson:${BRIS_JETSON_ADDR:-192.168.50.1}"
  restart: "no"
  stop_signal: SIGTERM
  stop_grace_period: 10s

# --- one machine, the simulated rig (no TLS: one private compose network) ---------------------
x-sim: &sim
  profiles: [sim]
  image: bris/cpu:dev
  build: *build-cpu
  env_file: deploy/config/sim.env
  restart: "no"
  depends_on:
    router-sim:
      condition: service_started
  stop_signal: SIGTERM
  stop_grace_period: 10s

services:
  # ============================== jetson ======================================================
  router:
    profiles: [jetson]
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    network_mode: host
    # Receive/transmit threads so a dead workstation link cannot freeze the router for
    # Zenoh's 10 s TLS linger (the file says why).
    env_file: deploy/config/router.env
    volumes:
      - ./deploy/zenoh/jetson-router.json5:/etc/zenoh/router.json5:ro
      - ./deploy/certs/out/router:/etc/bris/tls:ro
    # Restarting the router by itself would reconnect a rig mid-procedure with nobody
    # deciding to; every driver is in its safe state while it is down.
    restart: "no"

  supervisor:
    <<: *jetson
    # SCHED_FIFO, with the MPC: a command's hops do not wait behind ordinary processes for a
    # core (docs/safety.md); refused without CAP_SYS_NICE, it runs on with a warning.
    command: ["run", "supervisor", "--set", "realtime_priority=20"]
    cap_add: [SYS_NICE]
    volumes:
      - ./deploy/zenoh/jetson-client.json5:/etc/bris/zenoh/client.json5:ro
      - ./deploy/certs/out/supervisor:/etc/bris/tls:ro
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "supervisor"]

  tendon-driver:
    <<: *jetson
    # The U2D2 (Dynamixel bus) at a fixed path inside; BRIS_DXL_PORT names it on the host
    # (a /dev/serial/by-id/... path survives re-plugging, deploy/README.md).
    command: ["run", "tendon-driver", "--set", "port=/dev/ttyDXL"]
    devices:
      - "${BRIS_DXL_PORT:-/dev/ttyUSB0}:/dev/ttyDXL"
    volumes:
      - ./deploy/zenoh/jetson-client.json5:/etc/bris/zenoh/client.json5:ro
      - ./deploy/certs/out/tendon-driver:/etc/bris/tls:ro
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "tendon-driver"]

  linear-driver:
    <<: *jetson
    # The stepper board's USB CDC port (FOB insertion, ET advance).
    command: ["run", "linear-driver", "--set", "port=/dev/ttySTEPPER"]
    devices:
      - "${BRIS_STEPPER_PORT:-/dev/ttyACM0}:/dev/ttySTEPPER"
    volumes:
      - ./deploy/zenoh/jetson-client.json5:/etc/bris/zenoh/client.json5:ro
      - ./deploy/certs/out/linear-driver:/etc/bris/tls:ro
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "linear-driver"]

  arm-driver:
    <<: *jetson
    # The UFactory xArm over the rig's Ethernet; nothing moves at start-up or after a
    # reconnect until an approved command says so.
    command: ["run", "arm-driver", "--set", "backend=xarm", "--set", "xarm_host=${BRIS_XARM_HOST:-192.168.1.200}"]
    volumes:
      - ./deploy/zenoh/jetson-client.json5:/etc/bris/zenoh/client.json5:ro
      - ./deploy/certs/out/arm-driver:/etc/bris/tls:ro
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "arm-driver"]

  camera-fob:
    <<: *jetson
    command: ["run", "camera", "--set", "instance=camera-fob", "--set", "camera=fob", "--set", "source=device", "--set", "device=0"]
    devices:
      - "${BRIS_FOB_CAMERA:-/dev/video0}:/dev/video0"
    volumes:
      - ./deploy/zenoh/jetson-client.json5:/etc/bris/zenoh/client.json5:ro
      - ./deploy/certs/out/camera:/etc/bris/tls:ro
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "camera-fob"]

  camera-mouthpiece:
    <<: *jetson
    command: ["run", "camera", "--set", "instance=camera-mouthpiece", "--set", "camera=mouthpiece", "--set", "source=device", "--set", "device=1"]
    devices:
      - "${BRIS_MOUTHPIECE_CAMERA:-/dev/video2}:/dev/video1"
    volumes:
      - ./deploy/zenoh/jetson-client.json5:/etc/bris/zenoh/client.json5:ro
      - ./deploy/certs/out/camera:/etc/bris/tls:ro
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "camera-mouthpiece"]

  joystick:
    <<: *jetson
    # SDL2 reads the HID joystick from /dev/input; udev's database tells it what is what.
    command: ["run", "joystick"]
    devices:
      - "/dev/input:/dev/input"
    volumes:
      - ./deploy/zenoh/jetson-client.json5:/etc/bris/zenoh/client.json5:ro
      - ./deploy/certs/out/joystick:/etc/bris/tls:ro
      - /run/udev:/run/udev:ro
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "joystick"]

  teleop:
    <<: *jetson
    # Joystick state → command requests only; the supervisor approves.
    command: ["run", "teleop"]
    volumes:
      - ./deploy/zenoh/jetson-client.json5:/etc/bris/zenoh/client.json5:ro
      - ./deploy/certs/out/teleop:/etc/bris/tls:ro
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "teleop"]

  mpc:
    <<: *jetson
    # Tip reference → tendon and insertion requests (the supervisor approves) at 50 Hz, on
    # the learned dynamics shipped in the package; SCHED_FIFO as the supervisor.
    command: ["run", "mpc", "--set", "realtime_priority=20"]
    cap_add: [SYS_NICE]
    volumes:
      - ./deploy/zenoh/jetson-client.json5:/etc/bris/zenoh/client.json5:ro
      - ./deploy/certs/out/mpc:/etc/bris/tls:ro
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "mpc"]

  recorder:
    <<: *jetson
    command: ["run", "recorder", "--set", "output_dir=/recordings"]
    # Passive (it puts only its health): restarting keeps the audit trail going.
    restart: on-failure
    volumes:
      - ./deploy/zenoh/jetson-client.json5:/etc/bris/zenoh/client.json5:ro
      - ./deploy/certs/out/recorder:/etc/bris/tls:ro
      - ${BRIS_RECORDINGS:-./recordings}:/recordings
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "recorder"]

  # ============================== workstation =================================================
  perception:
    <<: *workstation
    # FOB frames from the Jetson → airway assessment and overlay, on this host's GPU
    # (Depth Anything V2 Base, fp16, from local weights: docs/perception.md says where they
    # come from; BRIS__BACKEND=tiny is the CPU fallback shipped in the package).
    command: ["run", "perception", "--config", "/etc/bris/perception.toml"]
    volumes:
      - ./deploy/config/perception-workstation.toml:/etc/bris/perception.toml:ro
      - ./deploy/zenoh/perception-client.json5:/etc/bris/zenoh/client.json5:ro
      - ./deploy/certs/out/perception:/etc/bris/tls:ro
      - ${BRIS_DEPTH_ANYTHING_WEIGHTS:-./weights/depth-anything}:/opt/bris/weights/depth-anything:ro
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "perception"]

  console:
    <<: *workstation
    # The operator's screen on this host only (an HTTPS proxy in front for anything else).
    restart: on-failure
    command: ["run", "console", "--set", "http_host=0.0.0.0", "--set", "http_port=8080"]
    ports:
      - "127.0.0.1:8080:8080"
    volumes:
      - ./deploy/zenoh/workstation-client.json5:/etc/bris/zenoh/client.json5:ro
      - ./deploy/certs/out/console:/etc/bris/tls:ro
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "console"]

  # ============================== sim (one machine) ===========================================
  router-sim:
    profiles: [sim, synthetic]
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    env_file: deploy/config/router.env
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "127.0.0.1:7447:7447"
    restart: "no"

  sim:
    <<: *sim
    # The simulated rig in real time: serves the emulated Dynamixel bus and stepper board on
    # ptys linked at /run/bris/dxl and /run/bris/stepper, publishes the shape sensor, the
    # cameras and sim/truth. A pty lives in one devpts instance: the sim and the wire
    # drivers share the host's /dev/pts (as root, within Docker's default device rules for
    # ptys) and the links in the rig-links volume.
    command: ["run", "sim", "--set", "dynamixel_link=/run/bris/dxl", "--set", "stepper_link=/run/bris/stepper"]
    volumes:
      - /dev/pts:/dev/pts
      - rig-links:/run/bris
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "sim"]

  sim-tendon-driver:
    <<: *sim
    command: ["run", "tendon-driver", "--set", "port=/run/bris/dxl"]
    volumes:
      - /dev/pts:/dev/pts
      - rig-links:/run/bris
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "tendon-driver"]

  sim-linear-driver:
    <<: *sim
    command: ["run", "linear-driver", "--set", "port=/run/bris/stepper"]
    volumes:
      - /dev/pts:/dev/pts
      - rig-links:/run/bris
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "linear-driver"]

  sim-arm-driver:
    <<: *sim
    # The kinematic simulator arm in-process (backend=sim).
    command: ["run", "arm-driver"]
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "arm-driver"]

  sim-operator:
    <<: *sim
    # A simulated Operator A in place of the joystick: follows the cue and lumen vector.
    command: ["run", "sim-operator"]
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "sim-operator"]

  sim-teleop:
    <<: *sim
    command: ["run", "teleop"]
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "teleop"]

  sim-mpc:
    <<: *sim
    command: ["run", "mpc"]
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "mpc"]

  sim-supervisor:
    <<: *sim
    command: ["run", "supervisor"]
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "supervisor"]

  sim-perception:
    <<: *sim
    # The CPU default backend.
    command: ["run", "perception"]
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "perception"]

  sim-recorder:
    <<: *sim
    command: ["run", "recorder", "--set", "output_dir=/recordings"]
    restart: on-failure
    volumes:
      - ${BRIS_RECORDINGS:-./recordings}:/recordings
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "recorder"]

  sim-console:
    <<: *sim
    restart: on-failure
    command: ["run", "console", "--set", "http_host=0.0.0.0", "--set", "http_port=8080"]
    ports:
      - "127.0.0.1:8080:8080"
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "console"]

  # ============================== synthetic (one machine, no physics) =========================
  synthetic:
    <<: *sim
    profiles: [synthetic]
    # Simulated publishers of every sensor and camera stream (no sim, no drivers needed).
    command: ["run", "synthetic"]
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "synthetic"]

  synthetic-joystick:
    <<: *sim
    profiles: [synthetic]
    # Until a device is there it reports joystick_lost and publishes the neutral state.
    command: ["run", "joystick"]
    healthcheck:
      <<: *health
      test: ["CMD", "python3", "/opt/bris/deploy/tools/netcheck.py", "health", "--service", "joystick"]

volumes:
  rig-links: {}
