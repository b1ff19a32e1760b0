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
  // HTML-CSS output with the STIX-Web fonts the site carries, in every browser. MathJax
  // measures fonts against an empty one, declared with src url('about:blank'), which a
  // served page may not load (a CORS error); a local() font that does not exist is as
  // empty and asks nothing of the network.
  MMLorHTML: { prefer: "HTML" },
  "HTML-CSS": {
    availableFonts: [],
    preferredFont: null,
    webFont: "STIX-Web",
    imageFont: null,
    styles: { "@font-face": { "font-family": "MathJax_Blank", src: "local('MathJax_Blank')" } }
  },
  messageStyle: "none",
  showMathMenu: false
};
