# The mocapbench daemon (and its one-shot migration): `docker compose up` (docker-compose.yml).
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /opt/mocapbench
COPY pyproject.toml README.md ./
COPY motion motion
COPY scoring scoring
COPY adapters adapters
COPY protocol protocol
COPY daemon daemon
COPY config config
# the hardware backends a station may drive, and PostgreSQL
RUN pip install ".[modbus,serial,canopen,postgres]"
RUN useradd --system --create-home --home-dir /var/lib/mocapbench mocapbench \
    && mkdir -p /data && chown mocapbench /data
USER mocapbench
WORKDIR /data
ENV MOCAPBENCH_DATA_DIR=/data
EXPOSE 8765
ENTRYPOINT ["mocapbench"]
CMD ["serve"]
