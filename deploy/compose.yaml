# The simulated lab: a Zenoh router and the sim, guidance and policy services, one container each.
#   docker compose -f deploy/compose.yaml up
# Other machines (training workers, a tracker, a replay) join by connecting to tcp/<server>:7447.
# Set a task by publishing koi/fish1/path and koi/fish1/reset (proto/README.md), or run
#   koi up --sim on a workstation for the self-contained loop.
x-koi: &koi
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: koi:latest
  restart: unless-stopped
  depends_on: [router]

services:
  router:
    <<: *koi
    depends_on: []
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]
  sim:
    <<: *koi
    command: ["sim", "--connect", "tcp/router:7447"]
  guidance:
    <<: *koi
    command: ["guidance", "--connect", "tcp/router:7447"]
  policy:
    <<: *koi
    command: ["policy", "--policy", "los", "--connect", "tcp/router:7447"]
  record:
    <<: *koi
    command: ["record", "--connect", "tcp/router:7447", "--out", "/recordings/session.mcap", "--rotate-minutes", "60"]
    volumes: ["./recordings:/recordings"]
    stop_signal: SIGINT
