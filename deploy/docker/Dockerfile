# BIMRL runtime images, one Dockerfile with two targets: `learner` and `actor`.
#
# Nothing is compiled here. The build context is a staging folder made by
# deploy/docker/stage.sh from prebuilt release binaries and the libtorch
# shared libraries they need:
#
#   deploy/docker/stage.sh                        # -> deploy/docker/stage/cpu
#   docker build -f deploy/docker/Dockerfile --target learner \
#       -t bimrl/learner:0.1.0 deploy/docker/stage/cpu
#   docker build -f deploy/docker/Dockerfile --target actor \
#       -t bimrl/actor:0.1.0 deploy/docker/stage/cpu
#
#   deploy/docker/stage.sh --variant cuda         # -> deploy/docker/stage/cuda
#   docker build -f deploy/docker/Dockerfile --target learner \
#       -t bimrl/learner:0.1.0-cuda deploy/docker/stage/cuda
#
# The base is a build argument: debian:bookworm-slim where a registry is
# reachable, or the locally built equivalent where none is:
#   deploy/base-image/build-base.sh
#   docker build --build-arg BASE_IMAGE=bimrl/debian-base:bookworm ...
# Any Debian 12 image works: the staged libraries need only libc6, libstdc++6,
# libgcc-s1 and zlib1g from it (stage.sh prints the exact list).
#
# Deliberately absent: a `# syntax=` line (BuildKit would pull a frontend
# image), COPY --chmod/--link (the classic builder of Debian's docker.io lacks
# them), and a VOLUME (Kubernetes and compose mount the run directory
# themselves; an anonymous volume would only leak).
#
# Stage order matters for the classic builder, which builds every stage
# before the target: `learner` comes before `actor`, so a CUDA context that
# holds only bin/learner can still build `--target learner`.

ARG BASE_IMAGE=debian:bookworm-slim

FROM ${BASE_IMAGE} AS runtime
# The unprivileged account the Kubernetes manifests run as (runAsUser 10001).
ARG BIMRL_UID=10001
RUN groupadd --system --gid "${BIMRL_UID}" bimrl \
 && useradd --system --uid "${BIMRL_UID}" --gid bimrl --home-dir /var/lib/bimrl \
        --no-create-home --shell /usr/sbin/nologin bimrl \
 && mkdir -p /var/lib/bimrl/run /etc/bimrl \
 && chown -R bimrl:bimrl /var/lib/bimrl
# The binaries' rpath is $ORIGIN/../lib, i.e. this folder (set by stage.sh),
# so no LD_LIBRARY_PATH is needed. Libraries change less often than binaries:
# their layer comes first and is shared by both targets.
COPY lib/ /opt/bimrl/lib/
# One libtorch intra-op thread unless the deployment says otherwise
# (the manifests set OMP_NUM_THREADS from the CPU limit).
ENV PATH=/opt/bimrl/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    OMP_NUM_THREADS=1
WORKDIR /var/lib/bimrl
USER ${BIMRL_UID}:${BIMRL_UID}
LABEL org.opencontainers.image.title="bimrl" \
      org.opencontainers.image.description="BIMRL distributed meta-RL runtime (libtorch from the PyTorch 2.15.0 wheel)"

FROM runtime AS learner
COPY bin/learner /opt/bimrl/bin/learner
# gRPC (actors, grpc.health.v1) and Prometheus metrics, as in deploy/k8s.
EXPOSE 50051 9090
# Exec form: the learner is PID 1 and receives SIGTERM itself, which makes it
# write its final checkpoint.
ENTRYPOINT ["/opt/bimrl/bin/learner"]

FROM runtime AS actor
COPY bin/actor /opt/bimrl/bin/actor
ENTRYPOINT ["/opt/bimrl/bin/actor"]
