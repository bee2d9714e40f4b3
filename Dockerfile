# The image the cluster files name (registry.example.com/empire:latest, "your build of this
# checkout": cluster/kuberay/*.yaml): Ray's own CUDA image of the Ray version the suite passes
# with, this checkout at /app, installed with the exact versions of constraints.txt and the CUDA
# build of the same torch (PyPI's Linux wheels of torch are the CUDA ones).
#
#   docker build -t registry.example.com/empire:latest .
#   docker push registry.example.com/empire:latest
#
# Not built by the test suite (its machine has no Docker daemon); cluster/README.md says how to
# check an image before a run.
ARG RAY_VERSION=2.61.0
FROM rayproject/ray:${RAY_VERSION}-py311-gpu

# FFmpeg's libraries for OpenCV's and PyAV's video decoding of EgoDex's MP4s.
USER root
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends ffmpeg && rm -rf /var/lib/apt/lists/*
USER ray

WORKDIR /app
# The dependencies first, in their own layer: a code change does not reinstall them.
COPY --chown=ray:users pyproject.toml constraints.txt README.md ./
COPY --chown=ray:users empire/__init__.py empire/__init__.py
RUN pip install --no-cache-dir torch==2.13.0 \
    && pip install --no-cache-dir -c constraints.txt -e . \
    && pip install --no-cache-dir --no-deps depth-anything-3==0.1.1
# Then the checkout itself (.dockerignore keeps runs/, .venv/ and caches out).
COPY --chown=ray:users . .
RUN pip install --no-cache-dir --no-deps -e . && python -c "import empire, ray, torch; print(ray.__version__, torch.__version__)"
