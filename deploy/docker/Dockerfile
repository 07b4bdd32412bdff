# relight: coordinator (`relight`) and worker (`relight-worker`) in one small image.
# Build from the repository root:  docker build -f deploy/docker/Dockerfile -t relight .
# syntax=docker/dockerfile:1

FROM rust:1.95-bookworm AS build
WORKDIR /src
# 1. Dependencies only: manifests and empty sources, so this layer is cached until Cargo.lock
#    or a manifest changes.
COPY Cargo.toml Cargo.lock rustfmt.toml ./
COPY proto/Cargo.toml proto/build.rs proto/relight.proto proto/
COPY worker/Cargo.toml worker/
COPY coordinator/Cargo.toml coordinator/
COPY tests/Cargo.toml tests/
RUN mkdir -p proto/src worker/src/bin/relight-worker coordinator/src tests scenes/cornell \
 && echo 'pub mod v1 { tonic::include_proto!("relight.v1"); }' > proto/src/lib.rs \
 && touch worker/src/lib.rs coordinator/src/lib.rs tests/lib.rs \
 && echo 'fn main() {}' > worker/src/bin/relight-worker/main.rs \
 && echo 'fn main() {}' > coordinator/src/main.rs \
 && for t in $(sed -n 's/^path = "\(.*\)"/\1/p' tests/Cargo.toml); do mkdir -p "$(dirname "tests/$t")" && touch "tests/$t"; done \
 && cargo build --release --locked -p relight -p relight-worker
# 2. The sources.
COPY . .
RUN touch proto/src/lib.rs worker/src/lib.rs coordinator/src/lib.rs coordinator/src/main.rs worker/src/bin/relight-worker/main.rs \
 && cargo build --release --locked -p relight -p relight-worker

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /work --create-home relight
COPY --from=build /src/target/release/relight /src/target/release/relight-worker /usr/local/bin/
COPY --from=build /src/scenes /scenes
USER 10001
WORKDIR /work
EXPOSE 7878 9100
ENTRYPOINT []
CMD ["relight", "--help"]
