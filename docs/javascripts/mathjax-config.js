// MathJax 2.7 settings (loaded before MathJax itself, which the site carries in
// assets/mathjax: see docs/_hooks/offline_math.py). pymdownx.arithmatex (generic mode)
// wraps every formula in \( \) or \[ \] inside an element of class "arithmatex";
// only those elements are typeset.
window.MathJax = {
  tex2jax: {
    inlineMath: [["\\(", "\\)"]],
    displayMath: [["\\[", "\\]"]],
    processEscapes: true,
    processEnvironments: true,
    ignoreClass: ".*",
    processClass: "arithmatex"
  },
  // HTML-CSS output with the STIX-Web fonts the site carries, in every browser (the
  // combined configuration would pick native MathML in Chrome, with fonts it lacks)
  MMLorHTML: { prefer: "HTML" },
  "HTML-CSS": { availableFonts: [], preferredFont: null, webFont: "STIX-Web", imageFont: null },
  messageStyle: "none",
  showMathMenu: false
};
