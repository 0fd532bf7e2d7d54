# The lab: one image (deploy/Dockerfile), the service chosen by its command; configuration by
# environment and mounted files. Every container runs as its lab identity (--identity, its own
# credentials entry only, from `koi secrets deploy/secrets`); the router enforces the lab's access
# control (deploy/router.json5: only the policy may put actions, over mutual TLS).
#
#   koi secrets deploy/secrets                                  # once
#   docker compose -f deploy/compose.yaml --profile lab up      # camera, tracker, radio: the real tank
#   docker compose -f deploy/compose.yaml --profile sim up      # the simulated fish instead
#   docker compose -f deploy/compose.yaml --profile box up      # the lab in a box: camera and radio emulated
#   docker compose -f deploy/compose.yaml --profile train up    # + a worker that trains and publishes a policy
#   docker compose -f deploy/compose.yaml --profile replay up   # + a recording replayed under replay/
#
# Always: router, guidance (step clock: the poses come from a camera or a real-time sim), policy,
# record (./recordings). A task (path + reset) comes from `koi task` or `koi up --compose PROFILE`,
# or from any client with the task identity. Other machines join at tcp/<server>:7447 (7448 TLS).
#
# This file is the one declaration of the lab's processes: `koi up` runs its services as local
# processes without Docker (koi.services.up.compose). `koi up --sim` is the sim profile (the
# camera profile with --camera tracker) with the variables below set from its flags, open (no
# identities, no access control) unless --secure; `koi up --compose P` / `--box` run a profile as
# written, with throwaway secrets.
#
# Variables (all optional): KOI_POLICY (los, mpc, or a policy file under /files: /files/policy.pt),
# KOI_MODEL and KOI_FISH_MODEL (a surrogate table / physics fish model under /files; empty: the
# shipped ones), KOI_ENGINE (surrogate | physics), KOI_SIM_CLOCK (realtime | lockstep),
# KOI_SIM_CAMERA (model | off: the physics sim's camera model), KOI_GUIDANCE_CLOCK (step | pose),
# KOI_CAMERA_SIZE, KOI_FILES (the host folder mounted at /files, default ./files), KOI_LOG,
# KOI_SECRETS_DIR, KOI_RECORDINGS, KOI_RUNS, KOI_ROUTER_PORT, KOI_ROUTER_TLS_PORT, KOI_EMULATOR_PORT,
# KOI_CAMERA, KOI_SERIAL, KOI_CALIBRATION, KOI_ALGO, KOI_REPLAY.
#
# Expected `docker-compose --profile P config --services` (tests/deploy/test_compose.py):
#   (none)  router guidance policy record
#   lab     + tracker radio
#   sim     + sim
#   camera  + sim-camera tracker-synthetic
#   box     + sim-truth tracker-synthetic emulator radio-box
#   train   + trainer
#   replay  + replay

x-koi: &koi
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: koi:latest
  restart: unless-stopped
  depends_on: [router]
  environment:
    KOI_SECRETS: /run/koi/secrets
    KOI_LOG: ${KOI_LOG:-info}

services:
  router:
    <<: *koi
    depends_on: []
    command: ["router", "--config", "/etc/koi/router.json5",
              "--listen", "tcp/0.0.0.0:${KOI_ROUTER_PORT:-7447}", "--listen", "tls/0.0.0.0:${KOI_ROUTER_TLS_PORT:-7448}"]
    ports: ["${KOI_ROUTER_PORT:-7447}:${KOI_ROUTER_PORT:-7447}", "${KOI_ROUTER_TLS_PORT:-7448}:${KOI_ROUTER_TLS_PORT:-7448}"]
    volumes:
      - ./router.json5:/etc/koi/router.json5:ro
      - ${KOI_SECRETS_DIR:-./secrets}/usrpwd.txt:/run/koi/secrets/usrpwd.txt:ro
      - ${KOI_SECRETS_DIR:-./secrets}/tls/ca.pem:/run/koi/secrets/tls/ca.pem:ro
      - ${KOI_SECRETS_DIR:-./secrets}/tls/router.pem:/run/koi/secrets/tls/router.pem:ro
      - ${KOI_SECRETS_DIR:-./secrets}/tls/router.key:/run/koi/secrets/tls/router.key:ro

  guidance:
    <<: *koi
    command: ["guidance", "--clock", "${KOI_GUIDANCE_CLOCK:-step}", "--identity", "guidance", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"]
    healthcheck: {test: ["CMD", "koi", "status", "--require", "guidance", "--identity", "guidance", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"], interval: 10s, timeout: 5s, retries: 3}
    volumes:
      - ${KOI_SECRETS_DIR:-./secrets}/only/guidance.json:/run/koi/secrets/credentials.json:ro

  policy:
    <<: *koi
    command: ["policy", "--policy", "${KOI_POLICY:-los}", "--model", "${KOI_MODEL:-}", "--identity", "policy",
              "--connect", "tls/router:${KOI_ROUTER_TLS_PORT:-7448}"]
    healthcheck: {test: ["CMD", "koi", "status", "--require", "policy", "--identity", "policy", "--connect", "tls/router:${KOI_ROUTER_TLS_PORT:-7448}"], interval: 10s, timeout: 5s, retries: 3}
    volumes:
      - ${KOI_SECRETS_DIR:-./secrets}/only/policy.json:/run/koi/secrets/credentials.json:ro
      - ${KOI_SECRETS_DIR:-./secrets}/tls/ca.pem:/run/koi/secrets/tls/ca.pem:ro
      - ${KOI_SECRETS_DIR:-./secrets}/tls/policy.pem:/run/koi/secrets/tls/policy.pem:ro
      - ${KOI_SECRETS_DIR:-./secrets}/tls/policy.key:/run/koi/secrets/tls/policy.key:ro
      - ${KOI_FILES:-./files}:/files:ro

  record:
    <<: *koi
    command: ["record", "--identity", "record", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}",
              "--out", "/recordings/session.mcap", "--rotate-minutes", "60"]
    healthcheck: {test: ["CMD", "koi", "status", "--require", "record", "--identity", "record", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"], interval: 10s, timeout: 5s, retries: 3}
    stop_signal: SIGINT
    volumes:
      - ${KOI_RECORDINGS:-./recordings}:/recordings
      - ${KOI_SECRETS_DIR:-./secrets}/only/record.json:/run/koi/secrets/credentials.json:ro

  # --- lab: the real tank -------------------------------------------------------------------------
  tracker:
    <<: *koi
    profiles: [lab]
    command: ["tracker", "--source", "/dev/video0", "--calibration", "/etc/koi/calibration.json",
              "--identity", "tracker", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"]
    healthcheck: {test: ["CMD", "koi", "status", "--require", "tracker", "--identity", "tracker", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"], interval: 10s, timeout: 5s, retries: 3}
    devices: ["${KOI_CAMERA:-/dev/video0}:/dev/video0"]
    volumes:
      - ${KOI_CALIBRATION:-./calibration.json}:/etc/koi/calibration.json:ro
      - ${KOI_SECRETS_DIR:-./secrets}/only/tracker.json:/run/koi/secrets/credentials.json:ro

  radio:
    <<: *koi
    profiles: [lab]
    command: ["radio", "--port", "/dev/ttyUSB0", "--key", "/run/koi/secrets/radio.key", "--identity", "radio",
              "--connect", "tls/router:${KOI_ROUTER_TLS_PORT:-7448}"]
    healthcheck: {test: ["CMD", "koi", "status", "--require", "radio", "--identity", "radio", "--connect", "tls/router:${KOI_ROUTER_TLS_PORT:-7448}"], interval: 10s, timeout: 5s, retries: 3}
    devices: ["${KOI_SERIAL:-/dev/ttyUSB0}:/dev/ttyUSB0"]
    volumes: &radio-secrets
      - ${KOI_SECRETS_DIR:-./secrets}/only/radio.json:/run/koi/secrets/credentials.json:ro
      - ${KOI_SECRETS_DIR:-./secrets}/radio.key:/run/koi/secrets/radio.key:ro
      - ${KOI_SECRETS_DIR:-./secrets}/tls/ca.pem:/run/koi/secrets/tls/ca.pem:ro
      - ${KOI_SECRETS_DIR:-./secrets}/tls/radio.pem:/run/koi/secrets/tls/radio.pem:ro
      - ${KOI_SECRETS_DIR:-./secrets}/tls/radio.key:/run/koi/secrets/tls/radio.key:ro

  # --- sim: the simulated fish instead of tracker and radio -------------------------------------
  sim:
    <<: *koi
    profiles: [sim]
    command: ["sim", "--engine", "${KOI_ENGINE:-surrogate}", "--clock", "${KOI_SIM_CLOCK:-realtime}",
              "--camera", "${KOI_SIM_CAMERA:-model}", "--model", "${KOI_MODEL:-}", "--fish-model", "${KOI_FISH_MODEL:-}",
              "--identity", "sim", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"]
    healthcheck: {test: ["CMD", "koi", "status", "--require", "sim", "--identity", "sim", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"], interval: 10s, timeout: 5s, retries: 3}
    volumes: &sim-volumes
      - ${KOI_SECRETS_DIR:-./secrets}/only/sim.json:/run/koi/secrets/credentials.json:ro
      - ${KOI_FILES:-./files}:/files:ro

  # --- camera: the simulated fish seen by the synthetic camera and the tracker (no radio) ---------
  sim-camera:
    <<: *koi
    profiles: [camera]
    command: ["sim", "--engine", "${KOI_ENGINE:-physics}", "--truth", "--model", "${KOI_MODEL:-}",
              "--fish-model", "${KOI_FISH_MODEL:-}", "--identity", "sim", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"]
    healthcheck: {test: ["CMD", "koi", "status", "--require", "sim", "--identity", "sim", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"], interval: 10s, timeout: 5s, retries: 3}
    volumes: *sim-volumes

  # --- box: the lab in a box (physics fish -> truth -> synthetic camera + tracker -> ... -> radio ->
  # the firmware emulator over a TCP link -> applied commands -> physics fish) ---------------------
  sim-truth:
    <<: *koi
    profiles: [box]
    command: ["sim", "--engine", "physics", "--truth", "--radio", "--model", "${KOI_MODEL:-}",
              "--fish-model", "${KOI_FISH_MODEL:-}", "--identity", "sim", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"]
    healthcheck: {test: ["CMD", "koi", "status", "--require", "sim", "--identity", "sim", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"], interval: 10s, timeout: 5s, retries: 3}
    volumes: *sim-volumes

  tracker-synthetic:
    <<: *koi
    profiles: [box, camera]
    command: ["tracker", "--source", "synthetic:${KOI_CAMERA_SIZE:-1280x720}", "--identity", "tracker",
              "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"]
    healthcheck: {test: ["CMD", "koi", "status", "--require", "tracker", "--identity", "tracker", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"], interval: 10s, timeout: 5s, retries: 3}
    volumes:
      - ${KOI_SECRETS_DIR:-./secrets}/only/tracker.json:/run/koi/secrets/credentials.json:ro

  emulator:
    <<: *koi
    profiles: [box]
    command: ["radio", "emulate", "--port", "listen://0.0.0.0:${KOI_EMULATOR_PORT:-7450}",
              "--key", "/run/koi/secrets/radio.key", "--identity", "radio",
              "--connect", "tls/router:${KOI_ROUTER_TLS_PORT:-7448}"]
    healthcheck: {test: ["CMD", "koi", "status", "--require", "emulator", "--identity", "radio", "--connect", "tls/router:${KOI_ROUTER_TLS_PORT:-7448}"], interval: 10s, timeout: 5s, retries: 3}
    volumes: *radio-secrets

  radio-box:
    <<: *koi
    profiles: [box]
    depends_on: [router, emulator]
    command: ["radio", "--port", "socket://emulator:${KOI_EMULATOR_PORT:-7450}", "--key", "/run/koi/secrets/radio.key",
              "--identity", "radio", "--connect", "tls/router:${KOI_ROUTER_TLS_PORT:-7448}"]
    healthcheck: {test: ["CMD", "koi", "status", "--require", "radio", "--identity", "radio", "--connect", "tls/router:${KOI_ROUTER_TLS_PORT:-7448}"], interval: 10s, timeout: 5s, retries: 3}
    volumes: *radio-secrets

  # --- train: a worker that trains and publishes its policy ------------------------------------
  trainer:
    <<: *koi
    profiles: [train]
    restart: "no"
    command: ["train", "--algo", "${KOI_ALGO:-a2c}", "--out", "/runs/train", "--publish", "--no-progress",
              "--identity", "trainer", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"]
    volumes:
      - ${KOI_RUNS:-./runs}:/runs
      - ${KOI_SECRETS_DIR:-./secrets}/only/trainer.json:/run/koi/secrets/credentials.json:ro

  # --- replay: a recording back onto the bus, under replay/ --------------------------------------
  replay:
    <<: *koi
    profiles: [replay]
    command: ["replay", "/recordings/${KOI_REPLAY:-session.mcap}", "--prefix", "replay", "--loop",
              "--identity", "replay", "--connect", "tcp/router:${KOI_ROUTER_PORT:-7447}"]
    volumes:
      - ${KOI_RECORDINGS:-./recordings}:/recordings:ro
      - ${KOI_SECRETS_DIR:-./secrets}/only/replay.json:/run/koi/secrets/credentials.json:ro
