# One image for the api and every worker; the command picks the role (docker-compose.yml).
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY dfsm_core ./dfsm_core
COPY service ./service
COPY workers ./workers
COPY migrations ./migrations
COPY examples ./examples
RUN pip install --no-cache-dir . \
 && pip install --no-cache-dir --no-deps 'rosco==2.10.6'
ENV DFSM_ARTIFACT_DIR=/data/artifacts
VOLUME ["/data"]
EXPOSE 8000
# the examples run as they are: the default turbine ships inside dfsm_core/data
#   docker run --rm IMAGE dfsm run examples/controller_mf.yaml
CMD ["dfsm", "serve", "--host", "0.0.0.0", "--port", "8000"]
