"""Prometheus metrics of one encoder instance, on their own registry (several apps may share a process)."""

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

_STAGE_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120)


class EncoderMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "inclet_encoder_requests", "Encode requests by method and outcome", ["method", "status"], registry=r
        )
        self.instructions = Counter(
            "inclet_encoder_instructions", "Instructions encoded (cached or not)", ["method"], registry=r
        )
        self.stage_seconds = Histogram(
            "inclet_encoder_stage_seconds",
            "Time per stage of an encode request (cache, generate, extract, project, total)",
            ["stage"],
            buckets=_STAGE_BUCKETS,
            registry=r,
        )
        self.cache_hits = Counter("inclet_encoder_cache_hits", "Cache hits (in-process or Redis)", registry=r)
        self.l1_hits = Counter("inclet_encoder_cache_l1_hits", "Hits served by the in-process cache", registry=r)
        self.cache_misses = Counter("inclet_encoder_cache_misses", "Cache misses", registry=r)
        self.computed = Counter(
            "inclet_encoder_computed_instructions", "Vectors this replica computed itself", registry=r
        )
        self.claim_waits = Counter(
            "inclet_encoder_claim_waits", "Misses served by waiting for another replica's computation", registry=r
        )
        self.queued_samples = Gauge(
            "inclet_encoder_queued_samples", "Samples of model work admitted and not yet finished", registry=r
        )
        self.cache_degraded = Gauge(
            "inclet_encoder_cache_degraded", "1 while the configured Redis is unreachable", registry=r
        )
        self.generated_tokens = Counter("inclet_encoder_generated_tokens", "Tokens sampled by the LLM", registry=r)
        self.demo_samples = Counter("inclet_encoder_demo_samples", "Demonstration samples drawn", registry=r)
        self.parse_failures = Counter(
            "inclet_encoder_demo_parse_failures", "Samples that did not parse as a demonstration", registry=r
        )
        self.demo_fallbacks = Counter(
            "inclet_encoder_demo_fallbacks", "Demonstration slots filled from raw text after the bound", registry=r
        )
