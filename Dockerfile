# Ladder's image: the API server and the worker (the same image; docker-compose.yml picks the
# command). CPU PyTorch; frames, policies and datasets live in the /data volume, which every
# container of a deployment shares.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu \
    LADDER_DATA_DIR=/data

RUN useradd --create-home --uid 1000 ladder \
    && mkdir -p /data && chown ladder:ladder /data

WORKDIR /app
# Dependencies first, so code changes do not reinstall torch.
COPY pyproject.toml README.md ./
RUN mkdir -p backend worker && touch backend/__init__.py worker/__init__.py \
    && pip install -e . && rm -rf backend worker

COPY alembic.ini ./
COPY migrations ./migrations
COPY backend ./backend
COPY worker ./worker
COPY frontend ./frontend
# An editable install: migrations and templates are found beside the code (backend/db/migrate.py,
# backend/api/pages/rendering.py look next to the package).
RUN pip install --no-deps -e .

USER ladder
VOLUME ["/data"]
EXPOSE 8000
# The worker finishes or releases its job on SIGTERM (worker/loop.py); compose gives it time.
STOPSIGNAL SIGTERM
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s \
  CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health', timeout=2)" || exit 1
CMD ["ladder", "serve", "--host", "0.0.0.0", "--port", "8000"]
