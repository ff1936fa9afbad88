# A stand-in for python:3.11-slim built from Debian's packages (see build-local-bases.sh). The build context holds
# ca-certificates/: the certificate authorities the building machine adds to Debian's, trusted here too.
ARG DEBIAN_IMAGE=inclet-local/debian:bookworm
FROM ${DEBIAN_IMAGE}
COPY ca-certificates/ /usr/local/share/ca-certificates/
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
    && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin /usr/share/doc/* /usr/share/man/*
# Debian's Python refuses system-wide pip installs (PEP 668); a venv first on PATH gives `python` and `pip` as
# python:3.11-slim has them. pip and Python's ssl use the system's authorities, the added ones included.
ENV PATH=/usr/local/python/bin:$PATH \
    LANG=C.UTF-8 \
    PIP_CERT=/etc/ssl/certs/ca-certificates.crt \
    SSL_CERT_FILE=/etc/ssl/certs/ca-certificates.crt
RUN python3 -m venv /usr/local/python && pip install -q --no-cache-dir --upgrade pip
CMD ["python3"]
