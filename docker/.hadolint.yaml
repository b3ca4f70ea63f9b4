# hadolint settings for docker/Dockerfile and docker/Dockerfile.cuda (tests/test_docker.py).
failure-threshold: info
ignored:
  # Pinning apt package versions breaks the build whenever the distribution publishes a fix
  # (old versions leave the archive); the pinned base image tag fixes the distribution release.
  - DL3008
