# Multi-stage build: compile in the Rust image, run in a slim Debian image as a non-root user.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY crates ./crates
COPY openapi ./openapi
COPY assets ./assets
COPY tests ./tests
RUN cargo build --release --locked -p visage --bin visage

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates curl \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --no-create-home visage \
    && mkdir -p /var/lib/visage && chown visage /var/lib/visage
COPY --from=build /src/target/release/visage /usr/local/bin/visage
USER visage
ENV VISAGE_ADDR=0.0.0.0:8080
# API keys (docs/security.md): mount a keys file here, e.g. `docker run -v $PWD/keys:/etc/visage/keys:ro ...`;
# on 0.0.0.0 the service refuses to start without keys (or VISAGE_INSECURE_NO_AUTH=true)
ENV VISAGE_API_KEYS_FILE=/etc/visage/keys
# session definitions (mesh, config, reference image) survive restarts here
ENV VISAGE_STORE=file:///var/lib/visage
VOLUME /var/lib/visage
EXPOSE 8080
HEALTHCHECK --interval=15s --timeout=3s --start-period=5s --retries=3 CMD curl -fsS http://127.0.0.1:8080/healthz || exit 1
ENTRYPOINT ["/usr/local/bin/visage"]
CMD ["serve"]
