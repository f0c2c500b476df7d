// What a symdex dashboard adds to viser's page, run once in every browser that opens it (sent by
// symdex/dashboard/page.py, which puts the tab's title in place of __TITLE__). viser draws the
// uPlot charts and keeps the GUI's values; this adds what it has no option for: the tab's title,
// a step cursor and the episodes' ends on the rollout's charts, a click on one of them seeking
// there, the left and right arrow keys stepping (viser's camera turns on them otherwise), and the
// training charts laid out in a grid. The server says which charts are which, the step on show,
// the first and last stored steps, where episodes ended and which commands the keys trigger, in
// the data-state of the element with id "symdex-page".
(() => {
  document.title = __TITLE__;
  const style = document.createElement("style");
  style.textContent = `.symdex-grid { display: grid; grid-template-columns: repeat(auto-fill, minmax(21em, 1fr));
    gap: 0.5em; align-items: start; }`;
  document.head.appendChild(style);

  const CURSOR = "#f08c00";
  const BOUNDARY = "rgba(110, 110, 110, 0.8)";
  let text = "";
  let state = { step: null, steps: null, episodes: [], cursor: [], grid: [], seek: null, keys: {} };

  function charts() {
    return (window.__viserTestpoints && window.__viserTestpoints.uplots) || {};
  }

  // Drawn after uPlot's own layers; a hook shared by every chart the server puts a cursor on.
  function drawCursor(u) {
    if (!u.symdexCursor || state.step === null) return;
    const ctx = u.ctx, box = u.bbox, ratio = window.devicePixelRatio || 1;
    const line = (step, colour, width, dash) => {
      const x = Math.round(u.valToPos(step, "x", true));
      if (x < box.left - 1 || x > box.left + box.width + 1) return;  // rounding puts the last step a pixel out
      ctx.beginPath();
      ctx.strokeStyle = colour;
      ctx.lineWidth = width * ratio;
      ctx.setLineDash(dash.map((d) => d * ratio));
      ctx.moveTo(x, box.top);
      ctx.lineTo(x, box.top + box.height);
      ctx.stroke();
    };
    ctx.save();
    for (const end of state.episodes) line(end, BOUNDARY, 1, [4, 3]);
    line(state.step, CURSOR, 2, []);
    ctx.restore();
  }

  // A click that did not drag (uPlot zooms on a drag) seeks to the step under it, as typing it
  // into "Go to step" does. A drag zooms the chart until a double click resets it.
  function seekOnClick(chart) {
    let down = null;
    chart.over.addEventListener("mousedown", (e) => { down = [e.clientX, e.clientY]; });
    chart.over.addEventListener("dblclick", () => { chart.symdexZoomed = false; });
    chart.over.addEventListener("click", (e) => {
      const dragged = down && Math.abs(e.clientX - down[0]) + Math.abs(e.clientY - down[1]) > 4;
      if (dragged) chart.symdexZoomed = true;
      if (!down || dragged || !state.seek) return;
      const step = Math.round(chart.posToVal(e.offsetX, "x"));
      window.__viserMutable.sendMessage({ type: "GuiUpdateMessage", uuid: state.seek, updates: { value: step } });
    });
  }

  function update() {
    const element = document.getElementById("symdex-page");
    if (element !== null && element.dataset.state !== text) {
      text = element.dataset.state;
      state = JSON.parse(text);
    }
    const all = charts();
    for (const uuid of state.cursor) {
      const entry = all[uuid];
      if (!entry) continue;
      const chart = entry.chart;
      if (!chart.symdexCursor) {
        chart.symdexCursor = true;
        chart.hooks.draw = chart.hooks.draw || [];
        if (!chart.hooks.draw.includes(drawCursor)) chart.hooks.draw.push(drawCursor);
        seekOnClick(chart);
      }
      // Unzoomed, every chart spans the stored timeline, so that the cursor and the episodes' ends
      // fall on each: a chart's own range starts where all its series first had a value (step 55
      // for box-lift's), and viser keeps it relative to the data's ends as the data changes.
      const [first, last] = state.steps || [];
      if (!chart.symdexZoomed && last > first && (chart.scales.x.min !== first || chart.scales.x.max !== last)) {
        chart.setScale("x", { min: first, max: last });
      }
      // Each chart remembers the state it was drawn with: one rebuilt by viser, or missed, catches up.
      if (chart.symdexDrawn !== text) {
        chart.symdexDrawn = text;
        chart.redraw(false);
      }
    }
    for (const uuid of state.grid) {
      const entry = all[uuid];
      const container = entry && entry.chart.root.closest(".uplot-container");
      const cell = container && container.parentElement;
      if (cell && cell.parentElement && !cell.parentElement.classList.contains("symdex-grid")) {
        cell.parentElement.classList.add("symdex-grid");
      }
    }
  }

  // Captured before viser's own listeners see the key: its camera's and its palette's hotkeys.
  window.addEventListener("keydown", (e) => {
    const command = state.keys[e.key];
    const typing = e.target instanceof Element && e.target.closest("input, textarea, select, [contenteditable]");
    if (!command || typing || e.altKey || e.ctrlKey || e.metaKey || e.shiftKey) return;
    e.preventDefault();
    e.stopImmediatePropagation();
    window.__viserMutable.sendMessage({ type: "CommandTriggerMessage", uuid: command });
  }, true);

  setInterval(update, 100);
})();
