"""What the tests and scripts build cases from: phantoms (synthetic anatomies written as case files)."""
