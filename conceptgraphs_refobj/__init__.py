"""Reference-object refinement for ConceptGraphs maps.

Known 3D models (a reference library) are matched to partial map objects,
registered into the map and replace the partial segments. Importing this
package has no side effects and loads no heavy dependency.
"""

__version__ = "0.1.0"
