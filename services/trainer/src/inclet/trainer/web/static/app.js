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
