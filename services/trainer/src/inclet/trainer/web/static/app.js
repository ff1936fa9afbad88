// The run page's success curve: drawn from the JSON its live fragment carries, redrawn each time htmx swaps a
// newer fragment in (the chart itself lives outside the fragment, so it is updated, not rebuilt).
(function () {
  let plot = null;

  function draw() {
    const box = document.getElementById("curve");
    const data = document.querySelector("#live .curve-data");
    if (!box || !data) return;
    const curve = JSON.parse(data.textContent);
    const columns = [curve.steps, curve.train, curve.test];
    box.dataset.points = String(curve.steps.length);
    if (plot) {
      plot.setData(columns);
      return;
    }
    const options = {
      width: Math.min(box.clientWidth || 720, 720),
      height: 280,
      scales: { x: { time: false }, y: { range: [0, 1] } },
      series: [
        { label: "steps" },
        { label: "train", stroke: "#1f77b4", width: 2, points: { show: true } },
        { label: "test", stroke: "#d62728", width: 2, points: { show: true } },
      ],
      axes: [{ label: "steps" }, { label: "success rate" }],
    };
    plot = new uPlot(options, columns, box);
  }

  document.addEventListener("DOMContentLoaded", draw);
  document.addEventListener("htmx:afterSettle", draw);
})();

// A form's 4xx answer (a refused field, a request too large) is a message for its target: htmx swaps only 2xx
// answers by default, which left the old result in place and said nothing.
document.addEventListener("htmx:beforeSwap", function (event) {
  const status = event.detail.xhr.status;
  if (status >= 400 && status < 500) {
    event.detail.shouldSwap = true;
    event.detail.isError = false;
  }
});

// While a form waits (an encode of a new instruction takes seconds to a minute on a CPU), its indicator counts
// the seconds, beside the time such requests took lately.
(function () {
  function counter(event) {
    const form = event.detail.elt;
    const selector = form && form.getAttribute && form.getAttribute("hx-indicator");
    const indicator = selector ? document.querySelector(selector) : null;
    return indicator ? indicator.querySelector(".elapsed") : null;
  }

  document.addEventListener("htmx:beforeRequest", function (event) {
    const elapsed = counter(event);
    if (!elapsed) return;
    const started = Date.now();
    elapsed.textContent = "0 s";
    clearInterval(elapsed.timer);
    elapsed.timer = setInterval(function () {
      elapsed.textContent = Math.round((Date.now() - started) / 1000) + " s";
    }, 500);
  });

  document.addEventListener("htmx:afterRequest", function (event) {
    const elapsed = counter(event);
    if (elapsed) clearInterval(elapsed.timer);
  });
})();
