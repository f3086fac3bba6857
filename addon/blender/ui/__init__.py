"""The add-on's user interface: what the user sees and presses in Properties > Render.

Declarations (``properties``, ``panels``, ``previews``), the operators behind the buttons (one
file each under ``operators/``), and the few stateful pieces they share: the render status
(``status``), the one mapping from the panel to a render (``request``), the modal driver
(``modal_render``), the result images, live re-filter and the cache probe.  Nothing is imported
or registered here: ``addon/blender/__init__.py`` registers the parts in order.
"""
