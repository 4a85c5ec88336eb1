# The mocapbench daemon (and its one-shot migration): `docker compose up` (docker-compose.yml).
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /opt/mocapbench
COPY pyproject.toml uv.lock README.md ./
COPY tools tools
COPY motion motion
COPY scoring scoring
COPY adapters adapters
COPY protocol protocol
COPY daemon daemon
COPY config config
# exactly the locked versions (uv pinned by hash), with the hardware backends a station may
# drive and PostgreSQL; the project itself installed as a regular (non-editable) package
ENV UV_PROJECT_ENVIRONMENT=/opt/venv UV_PYTHON_DOWNLOADS=never PATH=/opt/venv/bin:$PATH
RUN pip install --require-hashes -r tools/uv-requirements.txt \
    && uv sync --locked --no-editable --no-cache --python /usr/local/bin/python \
       --extra modbus --extra serial --extra canopen --extra postgres
RUN useradd --system --create-home --home-dir /var/lib/mocapbench mocapbench \
    && mkdir -p /data && chown mocapbench /data
USER mocapbench
WORKDIR /data
ENV MOCAPBENCH_DATA_DIR=/data
EXPOSE 8765
ENTRYPOINT ["mocapbench"]
CMD ["serve"]
