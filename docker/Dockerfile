# pickbrain service image (CPU only). Untested here: this machine has no Docker engine.
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1
WORKDIR /app

# torch first, from the CPU wheel index: a plain `torch` pulls a multi-GB CUDA build.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml README.md alembic.ini ./
COPY service ./service
COPY migrations ./migrations
COPY models ./models
COPY client ./client
# Editable, so Alembic finds migrations/ beside the package.
RUN pip install -e . ./client

EXPOSE 8000
# Keys come from the environment (PICKBRAIN_API_KEYS); without them the service only binds 127.0.0.1.
CMD ["pickbrain", "serve", "--host", "0.0.0.0", "--port", "8000"]
