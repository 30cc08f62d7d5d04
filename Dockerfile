# Multi-stage build: compile on the Rust image, run on Debian slim as a
# non-root user with the database on a volume.
#   docker build -t pilcod .
#   docker run -p 8080:8080 -v pilcod-data:/data pilcod
FROM rust:1.95-bookworm AS builder
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin pilcod \
    && cp target/release/pilcod /usr/local/bin/pilcod

FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin pilcod \
    && mkdir -p /data && chown pilcod:pilcod /data
COPY --from=builder /usr/local/bin/pilcod /usr/local/bin/pilcod
USER pilcod
WORKDIR /data
VOLUME ["/data"]
# Listening beyond loopback needs a bearer token: run with
#   docker run -e PILCOD_API_TOKEN=$(openssl rand -hex 32) -p 8080:8080 -v pilcod-data:/data pilcod
# (several tokens: comma-separated; PILCOD_READ_ONLY_TOKEN for readers).
ENV PILCOD_BIND=0.0.0.0:8080 \
    PILCOD_DATABASE_URL=sqlite:///data/pilcod.db \
    PILCOD_LOG_FORMAT=json
EXPOSE 8080
STOPSIGNAL SIGTERM
ENTRYPOINT ["pilcod"]
CMD ["serve"]
