# po4ao on a Zenoh router: `docker-compose -f compose/docker-compose.yml up`; with a GPU for the
# learner: `docker-compose -f compose/docker-compose.yml --profile gpu up --scale learner=0`. Services are Zenoh clients of the router; the loop name
# and scenario come from the environment (PO4AO_LOOP, PO4AO_SCENARIO).
version: "3.8"

x-po4ao: &po4ao
  build:
    context: ..
    dockerfile: compose/Dockerfile
  image: po4ao:latest
  depends_on: [router]
  restart: unless-stopped
  environment:
    PO4AO_LOOP: ${PO4AO_LOOP:-papyrus}

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh-router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"

  plant:
    <<: *po4ao
    command: ["po4ao-plant", "--scenario", "${PO4AO_SCENARIO:-nominal}", "--loop", "${PO4AO_LOOP:-papyrus}",
              "--mode", "client", "--connect", "tcp/router:7447", "--wait-actor", "600"]

  actor:
    <<: *po4ao
    cpuset: "0"  # the control loop's own core
    command: ["po4ao-actor", "--scenario", "${PO4AO_SCENARIO:-nominal}", "--loop", "${PO4AO_LOOP:-papyrus}",
              "--mode", "client", "--connect", "tcp/router:7447", "--cpu", "0"]

  learner:  # CPU fallback: away from the actor's core
    <<: *po4ao
    cpuset: "1"
    command: ["po4ao-learner", "--scenario", "${PO4AO_SCENARIO:-nominal}", "--loop", "${PO4AO_LOOP:-papyrus}",
              "--mode", "client", "--connect", "tcp/router:7447", "--device", "cpu", "--cpu", "1",
              "--checkpoint", "/data/learner.ckpt"]
    volumes:
      - learner-data:/data

  learner-gpu:  # the paper's proposal: training on its own GPU, away from the loop
    <<: *po4ao
    command: ["po4ao-learner", "--scenario", "${PO4AO_SCENARIO:-nominal}", "--loop", "${PO4AO_LOOP:-papyrus}",
              "--mode", "client", "--connect", "tcp/router:7447", "--device", "cuda",
              "--checkpoint", "/data/learner.ckpt"]
    volumes:
      - learner-data:/data
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    profiles: ["gpu"]

  viewer:  # rerun's web viewer (the services stream to it with --rerun connect once they log)
    <<: *po4ao
    depends_on: []
    command: ["rerun", "--serve-web", "--web-viewer-port", "9090", "--port", "9876"]
    ports:
      - "9090:9090"
      - "9876:9876"

volumes:
  learner-data:
