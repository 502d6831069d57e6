# lowdim: the API and its workers on the CPU build of torch.
# Build from the repository root:  docker build -f docker/Dockerfile -t lowdim .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    LOWDIM_DATA_DIR=/var/lib/lowdim \
    LOWDIM_MOCAP_DIR=/data/mocap \
    LOWDIM_CACHE_DIR=/var/cache/lowdim \
    LOWDIM_EXAMPLES_DIR=/app/examples

# The CPU wheel of the pinned torch (PyPI's default build carries CUDA, several GB).
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

WORKDIR /app
COPY pyproject.toml README.md ./
COPY solver solver
COPY schemas schemas
COPY service service
COPY examples examples
RUN pip install .

RUN useradd --create-home --uid 1000 lowdim \
    && mkdir -p /var/lib/lowdim /var/cache/lowdim \
    && chown lowdim /var/lib/lowdim /var/cache/lowdim
USER lowdim
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"
CMD ["lowdim", "serve", "--host", "0.0.0.0", "--port", "8000"]
