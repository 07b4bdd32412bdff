# relight: coordinator (`relight`) and worker (`relight-worker`) in one small image, built
# without the `study` feature (`relight study` and `relight bench`, and plotters with them).
# Build from the repository root:  docker build -f deploy/docker/Dockerfile -t relight .
# syntax=docker/dockerfile:1

FROM rust:1.95-bookworm AS build
WORKDIR /src
# 1. Dependencies only: manifests and empty sources, so this layer is cached until Cargo.lock
#    or a manifest changes.
COPY Cargo.toml Cargo.lock rustfmt.toml ./
COPY proto/Cargo.toml proto/build.rs proto/relight.proto proto/
COPY worker/Cargo.toml worker/
COPY worker/engine/Cargo.toml worker/engine/
COPY coordinator/Cargo.toml coordinator/
COPY coordinator/output/Cargo.toml coordinator/output/
COPY coordinator/cluster/Cargo.toml coordinator/cluster/
COPY coordinator/study/Cargo.toml coordinator/study/
COPY tests/Cargo.toml tests/
RUN for c in worker/engine worker coordinator/output coordinator/cluster coordinator/study coordinator; do \
      mkdir -p "$c/src" && touch "$c/src/lib.rs"; done \
 && mkdir -p proto/src tests scenes/cornell \
 && echo 'pub mod v1 { tonic::include_proto!("relight.v1"); }' > proto/src/lib.rs \
 && touch tests/lib.rs \
 && echo 'fn main() {}' > worker/src/main.rs \
 && echo 'fn main() {}' > coordinator/src/main.rs \
 && for t in $(sed -n 's/^path = "\(.*\)"/\1/p' tests/Cargo.toml); do mkdir -p "$(dirname "tests/$t")" && touch "tests/$t"; done \
 && cargo build --release --locked --no-default-features -p relight -p relight-worker
# 2. The sources (touched, so that cargo rebuilds the crates the empty stubs stood for).
COPY . .
RUN touch proto/src/lib.rs worker/engine/src/lib.rs worker/src/lib.rs worker/src/main.rs coordinator/output/src/lib.rs \
      coordinator/cluster/src/lib.rs coordinator/study/src/lib.rs coordinator/src/lib.rs coordinator/src/main.rs \
 && cargo build --release --locked --no-default-features -p relight -p relight-worker

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /work --create-home relight
COPY --from=build /src/target/release/relight /src/target/release/relight-worker /usr/local/bin/
COPY --from=build /src/scenes /scenes
USER 10001
WORKDIR /work
EXPOSE 7878 9100
ENTRYPOINT []
CMD ["relight", "--help"]
