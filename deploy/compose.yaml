# Three visage replicas behind NGINX (deploy/nginx.conf), with session definitions and track states in an
# S3-compatible server (moto's server mode; any S3 works: set the AWS_* variables and VISAGE_STORE).
#   cargo run --release -- key --tenant demo > deploy/keys.new   # line 1: the key; line 2: its line
#   tail -n 1 deploy/keys.new > deploy/keys; KEY=$(head -n 1 deploy/keys.new); rm deploy/keys.new
#   docker compose -f deploy/compose.yaml up --build
#   curl -s -X POST localhost:8080/v1/sessions -H "authorization: Bearer $KEY" \
#     -H 'content-type: application/json' -d '{"sample":"face"}'
# Kill a replica (docker compose kill visage-2): its sessions move to the next replica on the hash
# ring, which builds them from the bucket on first use; frames are retried there by NGINX.
x-visage: &visage
  build: ..
  environment: &env
    VISAGE_ADDR: 0.0.0.0:8080
    VISAGE_STORE: s3://visage/sessions
    # API keys (docs/security.md); the replicas refuse to start on 0.0.0.0 without them
    VISAGE_API_KEYS_FILE: /run/secrets/visage-keys
    AWS_ENDPOINT_URL: http://s3:5000
    AWS_ALLOW_HTTP: "true"
    AWS_ACCESS_KEY_ID: visage
    AWS_SECRET_ACCESS_KEY: visage-secret
    AWS_DEFAULT_REGION: us-east-1
    # sized from the bench: about 15 MB of factor per 13k-vertex session
    VISAGE_MAX_SESSION_BYTES: "1610612736"
    RUST_LOG: info
  secrets: [visage-keys]
  depends_on:
    bucket:
      condition: service_completed_successfully
  restart: unless-stopped

secrets:
  visage-keys:
    file: ./keys

services:
  s3:
    image: motoserver/moto:5.2.7
    environment:
      MOTO_PORT: "5000"
  bucket:
    image: curlimages/curl:8.11.1
    depends_on: [s3]
    # moto accepts an unsigned bucket creation; with another server use its own tool
    command: ["sh", "-c", "until curl -fsS -X PUT http://s3:5000/visage; do sleep 1; done"]
  visage-1: *visage
  visage-2: *visage
  visage-3: *visage
  nginx:
    image: nginx:1.27-bookworm
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "8080:8080"
    depends_on: [visage-1, visage-2, visage-3]
