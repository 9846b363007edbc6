# The sanex image: the API, standalone workers and the CLI (see compose.yaml).
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY engine engine
COPY evaluation evaluation
COPY service service
COPY storage storage
COPY workers workers
# torch is pinned to 2.13.0; point pip at a CPU-only index to avoid the large CUDA build.
RUN pip install --no-cache-dir ".[minari]"
ENV SANEX_DATA_DIR=/data
EXPOSE 8000
CMD ["sanex", "serve", "--host", "0.0.0.0", "--port", "8000"]
