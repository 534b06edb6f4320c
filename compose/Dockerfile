# The po4ao services (plant, actor, learner) in one image; compose/docker-compose.yml picks the command.
FROM python:3.11-slim
WORKDIR /opt/po4ao
# torch first, from the CPU index: an unpinned torch from PyPI pulls a multi-GB CUDA build. For a GPU
# learner, build with --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu124
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install --no-cache-dir --index-url ${TORCH_INDEX} "torch>=2.3"
COPY pyproject.toml README.md ./
COPY po4ao ./po4ao
COPY common ./common
COPY plant ./plant
COPY actor ./actor
COPY learner ./learner
COPY analysis ./analysis
COPY compose ./compose
RUN pip install --no-cache-dir . "rerun-sdk>=0.20"
CMD ["po4ao", "--help"]
