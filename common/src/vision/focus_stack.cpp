// focus_stack.cpp
