# A stand-in for redis:7-alpine built from Debian's packages (see build-local-bases.sh): redis-server and
# redis-cli on PATH, data in /data, running as the redis user.
ARG DEBIAN_IMAGE=inclet-local/debian:bookworm
FROM ${DEBIAN_IMAGE}
RUN apt-get update \
    && apt-get install -y --no-install-recommends redis-server \
    && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin /usr/share/doc/* /usr/share/man/* \
    && mkdir -p /data && chown redis:redis /data \
    # As in the official image, a redis-server started with no config file accepts connections from other
    # containers (Debian's build turns protected mode on), whatever arguments compose passes.
    && printf '#!/bin/sh\n[ "$1" = redis-server ] && shift && set -- redis-server --protected-mode no "$@"\nexec "$@"\n' \
        > /usr/local/bin/redis-entrypoint \
    && chmod +x /usr/local/bin/redis-entrypoint
VOLUME ["/data"]
WORKDIR /data
USER redis
EXPOSE 6379
ENTRYPOINT ["redis-entrypoint"]
CMD ["redis-server"]
